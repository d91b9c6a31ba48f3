//! The `.obj`-extended scene parser (the paper's "modified .obj"), and the
//! JSON front end.
//!
//! The grammar is written down in `scenes/FORMAT.md`. In short: one text file;
//! standard OBJ lines (`v`, `vt`, `vn`, `f`, `o`, `g`, `s`, `usemtl`,
//! `mtllib`) describe triangle meshes, and the extension keywords (`camera`,
//! `resolution`, `samples`, `background`, `material`, `sphere`, `plane`,
//! `quad`, `disc`, `pointlight`, `portal`) describe everything else.
//!
//! How it works: one pass over the lines checks every line (its keyword, the
//! count, syntax and finiteness of its numbers, face indices against the
//! vertices defined so far, the size [`Limits`]) and records a line number per
//! item. The mesh lines (already checked) are then handed to
//! [`tobj::load_obj_buf`] (triangulate, single index), which builds the
//! meshes. Material names are resolved after the whole file is read, so a
//! material may be used before it is defined. Finally
//! [`validate`](crate::scene::validate::validate_all) runs on the whole
//! description and each of its errors is mapped back to the line of the item
//! that caused it; the error on the earliest line is reported.
//!
//! Nothing here panics on any input, and memory is bounded by the limits.

use std::fmt;
use std::io::Read;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Component, Path, PathBuf};

use crate::scene::model::{
    CameraDesc, MaterialDesc, MaterialKind, MeshDesc, PointLightDesc, PortalDesc, Rgb,
    SceneDefaults, SceneDesc, ShapeDesc,
};
use crate::scene::validate::{
    Item, Limits, ValidationError, breaks_line, validate_each, validate_with,
};

/// A scene that could not be read, with where the problem is.
///
/// `Display` gives `file:line: keyword: message`, leaving out absent parts,
/// e.g. `scenes/x.obj:12: portal: linked to missing portal `b``. Without a
/// file but with a line it is `line 12: keyword: message`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SceneError {
    /// The file the line is in (the scene file, or an `.mtl` file it uses).
    pub file: Option<PathBuf>,
    /// 1-based line number of the offending line, when the fault is on one.
    pub line: Option<u32>,
    /// The keyword of that line (`portal`, `f`, `Kd`...), or for JSON the
    /// path of the offending item (`portals[1]`).
    pub keyword: Option<String>,
    /// What is wrong, in words.
    pub message: String,
}

impl SceneError {
    fn whole(message: impl Into<String>) -> Self {
        SceneError {
            file: None,
            line: None,
            keyword: None,
            message: message.into(),
        }
    }

    /// A line break other than `\n` and `\r\n` inside a line, if `raw`
    /// has one: a carriage return alone (classic Mac line endings), or a
    /// vertical tab, form feed, NEL or Unicode line or paragraph separator.
    /// Each reads as a space to the words of a line but does not end it, so
    /// a comment before one would hide what follows (a whole file, with Mac
    /// line endings).
    fn stray_line_break(file: Option<&Path>, line: u32, raw: &str) -> Option<Self> {
        let c = raw.chars().find(|&c| breaks_line(c))?;
        let message = if c == '\r' {
            "carriage return not followed by a newline: lines end in \\n or \\r\\n (old Mac line endings? convert the file)".to_string()
        } else {
            format!(
                "a line break other than a newline (U+{:04X}) inside a line: lines end in \\n or \\r\\n only",
                u32::from(c)
            )
        };
        Some(SceneError {
            file: file.map(Path::to_path_buf),
            line: Some(line),
            keyword: None,
            message,
        })
    }

    fn at(line: u32, keyword: &str, message: impl Into<String>) -> Self {
        SceneError {
            file: None,
            line: Some(line),
            keyword: Some(keyword.to_owned()),
            message: message.into(),
        }
    }
}

/// Characters of one quoted piece of the input (a keyword, a name, a
/// number) an error shows; the rest is counted, not echoed.
const SHOWN_TOKEN: usize = 64;
/// Characters of an error message past which it is cut whatever it holds.
const SHOWN_MESSAGE: usize = 2048;
/// How many names (spellings) `mtllib` lines may use per library allowed
/// (`Limits::max_mtl_files`); a name repeated is counted once.
const MTL_NAMES_PER_FILE: usize = 4;

impl SceneError {
    /// The error as it is shown: each `quoted` piece of the input cut to
    /// [`SHOWN_TOKEN`] characters, the message to [`SHOWN_MESSAGE`], and
    /// control and invisible characters escaped. A 50 MB name was echoed
    /// whole (twice) to a terminal or into an HTTP reply, and a NUL or a
    /// byte order mark in a name made an error that looked wrong.
    fn tidy(mut self) -> SceneError {
        self.message = tidy_text(&self.message, SHOWN_MESSAGE);
        self.keyword = self.keyword.map(|k| tidy_text(&k, SHOWN_TOKEN));
        self
    }
}

/// `s` with its backtick-quoted pieces cut to [`SHOWN_TOKEN`] characters,
/// control and invisible characters escaped, and all of it cut to `max`
/// characters as shown (backticks, escapes, the cut pieces' counts and the
/// final mark included, so no input gets past it).
fn tidy_text(s: &str, max: usize) -> String {
    // Room kept for the marks: a cut piece's count, or the final " …".
    const MARK: usize = 32;
    let room = max.saturating_sub(MARK);
    let mut out = String::new();
    let mut used = 0;
    let mut quoted = false;
    // Characters of the quoted piece so far.
    let mut piece = 0usize;
    let cut = |piece: usize| format!("… ({piece} characters)");
    for c in s.chars() {
        let mut shown = String::new();
        if c == '`' {
            if quoted && piece > SHOWN_TOKEN {
                shown.push_str(&cut(piece));
            }
            shown.push('`');
            quoted = !quoted;
            piece = 0;
        } else {
            if quoted {
                piece += 1;
                if piece > SHOWN_TOKEN {
                    continue;
                }
            }
            if c.is_control() || matches!(c, '\u{feff}' | '\u{200b}'..='\u{200f}') {
                shown.extend(c.escape_default());
            } else {
                shown.push(c);
            }
        }
        let len = shown.chars().count();
        if used + len > room {
            out.push_str(" …");
            return out;
        }
        used += len;
        out.push_str(&shown);
    }
    // A quote left open (a backtick of the input's own).
    if quoted && piece > SHOWN_TOKEN {
        out.push_str(&cut(piece));
    }
    out
}

impl fmt::Display for SceneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (&self.file, self.line) {
            (Some(file), Some(line)) => write!(f, "{}:{line}: ", file.display())?,
            (Some(file), None) => write!(f, "{}: ", file.display())?,
            (None, Some(line)) => write!(f, "line {line}: ")?,
            (None, None) => {}
        }
        if let Some(k) = &self.keyword {
            write!(f, "{k}: ")?;
        }
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for SceneError {}

/// Reads a scene file with the default [`Limits`]: `.json` (any case) as
/// JSON, anything else as `.obj`-extended, with `mtllib` files resolved in the
/// file's folder.
pub fn load_file(path: &Path) -> Result<SceneDesc, SceneError> {
    load_file_with_limits(path, &Limits::default())
}

/// [`load_file`] with explicit limits.
fn load_file_with_limits(path: &Path, limits: &Limits) -> Result<SceneDesc, SceneError> {
    let in_file = |mut e: SceneError| {
        if e.file.is_none() {
            e.file = Some(path.to_path_buf());
        }
        e
    };
    let text = read_text(path, limits.max_scene_bytes).map_err(in_file)?;
    let is_json = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    if is_json {
        parse_json_with_limits(&text, limits).map_err(in_file)
    } else {
        let base = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        parse_str_with_limits(&text, Some(base), limits).map_err(in_file)
    }
}

/// Parses `.obj`-extended text with the default [`Limits`].
///
/// `base_dir` is the folder `mtllib` files are resolved in (they may not
/// leave it); with `None`, `mtllib` is an error ("external files are not
/// allowed here"), which is what a scene received over the network wants.
pub fn parse_str(text: &str, base_dir: Option<&Path>) -> Result<SceneDesc, SceneError> {
    parse_str_with_limits(text, base_dir, &Limits::default())
}

/// [`parse_str`] with explicit limits.
pub fn parse_str_with_limits(
    text: &str,
    base_dir: Option<&Path>,
    limits: &Limits,
) -> Result<SceneDesc, SceneError> {
    if text.len() > limits.max_scene_bytes {
        return Err(SceneError::whole(format!(
            "scene is {} bytes, above the limit of {}",
            text.len(),
            limits.max_scene_bytes
        )));
    }
    let text = strip_bom(text);
    let mut p = Parser::new(base_dir, limits);
    for (i, raw) in text.lines().enumerate() {
        let line = u32::try_from(i + 1).unwrap_or(u32::MAX);
        // `lines` takes a `\r` off only before `\n`: any left is lone.
        if let Some(e) = SceneError::stray_line_break(None, line, raw) {
            return Err(e);
        }
        p.line(raw, line).map_err(SceneError::tidy)?;
    }
    p.finish().map_err(SceneError::tidy)
}

/// Parses the JSON (serde) form of [`SceneDesc`] with the default limits, then
/// validates it. Syntax errors carry serde_json's line (and its column, in the
/// message); validation errors name the item by its JSON path in `keyword`.
pub fn parse_json(text: &str) -> Result<SceneDesc, SceneError> {
    parse_json_with_limits(text, &Limits::default())
}

/// [`parse_json`] with explicit limits.
pub fn parse_json_with_limits(text: &str, limits: &Limits) -> Result<SceneDesc, SceneError> {
    if text.len() > limits.max_scene_bytes {
        return Err(SceneError::whole(format!(
            "scene is {} bytes, above the limit of {}",
            text.len(),
            limits.max_scene_bytes
        )));
    }
    let text = strip_bom(text);
    // serde_json puts an error at the very end of a text that ends in a
    // newline on the line after it (`{\n` fails at line 2): report the last
    // line instead, so the line is always one of the text's.
    let desc: SceneDesc =
        super::bounded::limited(limits, || serde_json::from_str(text)).map_err(|e| {
            SceneError {
                file: None,
                line: u32::try_from(e.line().min(text.lines().count().max(1)))
                    .ok()
                    .filter(|l| *l > 0),
                keyword: None,
                // The line is reported beside the message; keep only the column.
                message: {
                    let m = e.to_string();
                    let at = format!(" at line {} column {}", e.line(), e.column());
                    match m.strip_suffix(&at) {
                        Some(m) => format!("invalid JSON: {m} (column {})", e.column()),
                        None => format!("invalid JSON: {m}"),
                    }
                },
            }
            .tidy()
        })?;
    validate_with(&desc, limits).map_err(|e| json_validation_error(&e).tidy())?;
    Ok(desc)
}

fn json_validation_error(e: &ValidationError) -> SceneError {
    let mut message = e.message.clone();
    if let Some(r) = &e.related {
        message.push_str(&format!(" (see {})", r.json_path()));
    }
    SceneError {
        file: None,
        line: None,
        keyword: Some(e.item.json_path()),
        message,
    }
}

/// The text without a leading UTF-8 byte order mark (some editors write
/// one), which would otherwise be part of the first keyword.
pub fn strip_bom(text: &str) -> &str {
    text.strip_prefix('\u{feff}').unwrap_or(text)
}

/// Reads at most `max` bytes of UTF-8 text.
fn read_text(path: &Path, max: usize) -> Result<String, SceneError> {
    let file = std::fs::File::open(path)
        .map_err(|e| SceneError::whole(format!("cannot open the file: {e}")))?;
    let mut bytes = Vec::new();
    let cap = u64::try_from(max).unwrap_or(u64::MAX).saturating_add(1);
    file.take(cap)
        .read_to_end(&mut bytes)
        .map_err(|e| SceneError::whole(format!("cannot read the file: {e}")))?;
    if bytes.len() > max {
        return Err(SceneError::whole(format!(
            "file is larger than the limit of {max} bytes"
        )));
    }
    String::from_utf8(bytes).map_err(|e| {
        let valid = e.utf8_error().valid_up_to();
        let line = e.as_bytes()[..valid]
            .iter()
            .filter(|b| **b == b'\n')
            .count()
            + 1;
        SceneError {
            file: None,
            line: u32::try_from(line).ok(),
            keyword: None,
            message: "the file is not UTF-8 text".to_owned(),
        }
    })
}

/// Where an item was defined: the scene line, and for `.mtl` materials also
/// the `.mtl` file and its line.
#[derive(Debug, Clone)]
struct Origin {
    line: u32,
    keyword: String,
    mtl: Option<(PathBuf, u32)>,
}

impl Origin {
    fn scene(line: u32, keyword: &str) -> Self {
        Origin {
            line,
            keyword: keyword.to_owned(),
            mtl: None,
        }
    }

    /// Earliest line first; problems without a line (line 0) last.
    fn sort_key(&self) -> (u32, u32) {
        let line = if self.line == 0 { u32::MAX } else { self.line };
        (line, self.mtl.as_ref().map_or(0, |m| m.1))
    }

    fn error(&self, message: String) -> SceneError {
        match &self.mtl {
            Some((file, line)) => SceneError {
                file: Some(file.clone()),
                line: Some(*line),
                keyword: Some(self.keyword.clone()),
                message: format!(
                    "{message} (material library of `mtllib` at line {})",
                    self.line
                ),
            },
            None if self.line == 0 => SceneError::whole(message),
            None => SceneError::at(self.line, &self.keyword, message),
        }
    }

    fn describe(&self) -> String {
        match &self.mtl {
            Some((file, line)) => format!("{}:{line}", file.display()),
            None => format!("line {}", self.line),
        }
    }
}

/// A run of triangles using one `usemtl` (index into `Parser::usemtl`).
#[derive(Debug, Clone, Copy)]
struct MaterialRun {
    first_triangle: usize,
    usemtl: usize,
}

struct Parser<'a> {
    limits: &'a Limits,
    base_dir: Option<&'a Path>,
    canonical_base: Option<PathBuf>,

    camera: Option<(CameraDesc, u32)>,
    resolution: Option<(u32, u32, u32)>,
    samples: Option<(u32, u32)>,
    background: Option<(Rgb, u32)>,
    materials: Vec<MaterialDesc>,
    /// Where each material is defined (its `material` or `newmtl` line).
    material_origins: Vec<Origin>,
    /// Where each material's colour is given: the `material` line, or the
    /// `.mtl` statement its kind was taken from (`Kd`, `Ks` or `Ke`).
    material_value_origins: Vec<Origin>,
    shapes: Vec<ShapeDesc>,
    shape_lines: Vec<u32>,
    point_lights: Vec<PointLightDesc>,
    point_light_lines: Vec<u32>,
    portals: Vec<PortalDesc>,
    portal_lines: Vec<u32>,
    mtl_files: usize,
    /// Libraries read, by canonical path: naming one again (files joined
    /// with `cat`, exporters that write `mtllib` per object) reads nothing,
    /// where its materials were "defined twice".
    mtl_read: std::collections::HashSet<PathBuf>,
    /// Library names as written, each resolved once: a name repeated a
    /// million times cost a million path lookups (6 s for 6 MB).
    mtl_names: std::collections::HashSet<String>,

    // Mesh bookkeeping.
    n_v: usize,
    n_vt: usize,
    n_vn: usize,
    n_triangles: usize,
    /// The checked mesh lines, for tobj.
    obj_text: String,
    /// `(first triangle, line)` per face line, in order.
    face_lines: Vec<(usize, u32)>,
    /// `(name, line)` per `usemtl` line that a face uses, and the last one
    /// (a `usemtl` no face used is overwritten by the next: a file of
    /// nothing but `usemtl` lines held 2 GB for 255 MiB).
    usemtl: Vec<(String, u32)>,
    current_usemtl: Option<usize>,
    /// Each name `usemtl` lines give, with its first line: at most as many
    /// as the scene may have materials.
    usemtl_names: std::collections::HashMap<String, u32>,
    material_runs: Vec<MaterialRun>,
    /// `(line, keyword)` of the last `o`/`g` line, until a face starts its
    /// mesh (tobj starts one at the first face after such a line).
    group: Option<(u32, &'static str)>,
    /// Where each mesh starts: its `o`/`g` line, or the first face of the
    /// unnamed one.
    mesh_lines: Vec<(u32, &'static str)>,
}

/// The arguments of one line, consumed left to right.
struct Args<'t> {
    keyword: &'t str,
    line: u32,
    tokens: std::str::SplitWhitespace<'t>,
    /// 1-based position of the next argument.
    next: usize,
}

impl<'t> Args<'t> {
    fn err(&self, message: impl Into<String>) -> SceneError {
        SceneError::at(self.line, self.keyword, message)
    }

    fn token(&mut self, what: &str) -> Result<&'t str, SceneError> {
        let n = self.next;
        match self.tokens.next() {
            Some(t) => {
                self.next += 1;
                Ok(t)
            }
            None => Err(self.err(format!("missing {what} (argument {n})"))),
        }
    }

    /// A finite number.
    fn num(&mut self, what: &str) -> Result<f64, SceneError> {
        let n = self.next;
        let t = self.token(what)?;
        parse_finite(t).map_err(|m| self.err(format!("{what} (argument {n}): {m}")))
    }

    fn vec3(&mut self, what: &str) -> Result<[f64; 3], SceneError> {
        Ok([
            self.num(&format!("{what} x"))?,
            self.num(&format!("{what} y"))?,
            self.num(&format!("{what} z"))?,
        ])
    }

    fn rgb(&mut self, what: &str) -> Result<[f64; 3], SceneError> {
        Ok([
            self.num(&format!("{what} red"))?,
            self.num(&format!("{what} green"))?,
            self.num(&format!("{what} blue"))?,
        ])
    }

    /// A whole number that fits a `u32`.
    fn count(&mut self, what: &str) -> Result<u32, SceneError> {
        let n = self.next;
        let t = self.token(what)?;
        t.parse::<u32>().map_err(|_| {
            self.err(format!(
                "{what} (argument {n}): expected a whole number from 0 to {}, found `{t}`",
                u32::MAX
            ))
        })
    }

    /// A name (material or portal); its form is checked by validation.
    fn name(&mut self, what: &str) -> Result<String, SceneError> {
        Ok(self.token(what)?.to_owned())
    }

    fn has_more(&self) -> bool {
        self.tokens.clone().next().is_some()
    }

    fn end(mut self) -> Result<(), SceneError> {
        match self.tokens.next() {
            None => Ok(()),
            Some(t) => Err(self.err(format!(
                "unexpected extra argument `{t}` (argument {})",
                self.next
            ))),
        }
    }
}

/// Parses a plain float; rejects nan and infinities.
fn parse_finite(t: &str) -> Result<f64, String> {
    match t.parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        Ok(_) => Err(format!("`{t}` is not a finite number")),
        Err(_) => Err(format!("`{t}` is not a number")),
    }
}

/// Parses a float as tobj will read it (its private `Float` type is `f32`
/// unless tobj's `use_f64` feature is on; the type is taken from
/// [`tobj::Mesh::positions`]); rejects values that are not finite there.
fn parse_obj_float(t: &str) -> Result<f64, String> {
    fn parse_as<F: std::str::FromStr + Into<f64>>(_: &[F], t: &str) -> Result<f64, String> {
        match t.parse::<F>().map(Into::into) {
            Ok(x) if x.is_finite() => Ok(x),
            Ok(_) => Err(format!("`{t}` is not a finite number")),
            Err(_) => Err(format!("`{t}` is not a number")),
        }
    }
    parse_as(&tobj::Mesh::default().positions, t)
}

/// Whether `x / w` is finite as tobj computes it, in its `Float` type (see
/// [`parse_obj_float`]): `1e30 / 1e-30` is finite in `f64`, not in `f32`.
fn obj_quotient_finite(x: &str, w: &str) -> bool {
    fn quotient<F>(_: &[F], x: &str, w: &str) -> bool
    where
        F: std::str::FromStr + std::ops::Div<Output = F> + Into<f64>,
    {
        match (x.parse::<F>(), w.parse::<F>()) {
            (Ok(x), Ok(w)) => {
                let q: f64 = (x / w).into();
                q.is_finite()
            }
            _ => false,
        }
    }
    quotient(&tobj::Mesh::default().positions, x, w)
}

/// A colour from tobj in `f64`.
fn rgb_of<F: Into<f64> + Copy>(c: [F; 3]) -> Rgb {
    [c[0].into(), c[1].into(), c[2].into()]
}

/// The text after the keyword, trimmed (file and material names may hold
/// spaces, as in tobj).
fn rest_of_line<'t>(line: &'t str, keyword: &str) -> &'t str {
    let trimmed = line.trim_start();
    trimmed.get(keyword.len()..).unwrap_or("").trim()
}

const MATERIAL_KINDS: &str = "diffuse, mirror, glossy or emissive";

impl<'a> Parser<'a> {
    fn new(base_dir: Option<&'a Path>, limits: &'a Limits) -> Self {
        Parser {
            limits,
            base_dir,
            canonical_base: None,
            camera: None,
            resolution: None,
            samples: None,
            background: None,
            materials: Vec::new(),
            material_origins: Vec::new(),
            material_value_origins: Vec::new(),
            shapes: Vec::new(),
            shape_lines: Vec::new(),
            point_lights: Vec::new(),
            point_light_lines: Vec::new(),
            portals: Vec::new(),
            portal_lines: Vec::new(),
            mtl_files: 0,
            mtl_read: Default::default(),
            mtl_names: Default::default(),
            n_v: 0,
            n_vt: 0,
            n_vn: 0,
            n_triangles: 0,
            obj_text: String::new(),
            face_lines: Vec::new(),
            usemtl: Vec::new(),
            current_usemtl: None,
            usemtl_names: std::collections::HashMap::new(),
            material_runs: Vec::new(),
            group: None,
            mesh_lines: Vec::new(),
        }
    }

    fn line(&mut self, raw: &str, line: u32) -> Result<(), SceneError> {
        let text = match raw.find('#') {
            Some(i) => &raw[..i],
            None => raw,
        };
        let mut tokens = text.split_whitespace();
        let Some(keyword) = tokens.next() else {
            return Ok(());
        };
        let mut a = Args {
            keyword,
            line,
            tokens,
            next: 1,
        };
        match keyword {
            "camera" => self.camera(a),
            "resolution" => {
                if let Some((_, _, first)) = self.resolution {
                    return Err(a.err(format!("duplicate `resolution` (first at line {first})")));
                }
                let w = a.count("width W")?;
                let h = a.count("height H")?;
                a.end()?;
                self.resolution = Some((w, h, line));
                Ok(())
            }
            "samples" => {
                if let Some((_, first)) = self.samples {
                    return Err(a.err(format!("duplicate `samples` (first at line {first})")));
                }
                let n = a.count("sample count N")?;
                a.end()?;
                self.samples = Some((n, line));
                Ok(())
            }
            "background" => {
                if let Some((_, first)) = self.background {
                    return Err(a.err(format!("duplicate `background` (first at line {first})")));
                }
                let c = a.rgb("background")?;
                a.end()?;
                self.background = Some((c, line));
                Ok(())
            }
            "material" => self.material(a),
            "sphere" | "plane" | "quad" | "disc" => self.shape(a),
            "pointlight" => {
                if self.point_lights.len() >= self.limits.max_point_lights {
                    return Err(a.err(format!(
                        "more than {} point lights (the limit)",
                        self.limits.max_point_lights
                    )));
                }
                let position = a.vec3("position")?;
                let intensity = a.rgb("intensity")?;
                a.end()?;
                self.point_lights.push(PointLightDesc {
                    position,
                    intensity,
                });
                self.point_light_lines.push(line);
                Ok(())
            }
            "portal" => self.portal(a),
            "v" | "vt" | "vn" => self.vertex(a, text),
            "f" => self.face(a),
            "o" | "g" => {
                self.group = Some((line, if keyword == "o" { "o" } else { "g" }));
                self.obj_text.push_str(text.trim());
                self.obj_text.push('\n');
                Ok(())
            }
            // Smoothing groups do not matter to a ray tracer, but the line
            // is still one (`s foo bar` was taken).
            "s" => {
                let group = a.token("smoothing group")?;
                if group != "off" && group.parse::<u64>().is_err() {
                    return Err(a.err(format!(
                        "smoothing group: expected `off` or a whole number, found `{group}`"
                    )));
                }
                a.end()
            }
            "usemtl" => {
                let name = rest_of_line(text, keyword);
                if name.is_empty() {
                    return Err(a.err("missing material name"));
                }
                // Checked here, not only with the materials: every triangle
                // of the faces that follow keeps a copy of the name until
                // the scene is validated (a 50 kB name over 20 000 corners
                // took a gigabyte before it was found to name nothing).
                if let Err(m) = super::validate::name_check(name, self.limits.max_name_bytes) {
                    return Err(a.err(m));
                }
                if !self.usemtl_names.contains_key(name) {
                    // Any more and one of them names no material.
                    if self.usemtl_names.len() >= self.limits.max_materials {
                        return Err(a.err(format!(
                            "more material names in usemtl lines than a scene may have materials ({})",
                            self.limits.max_materials
                        )));
                    }
                    self.usemtl_names.insert(name.to_owned(), line);
                }
                let unused = self
                    .current_usemtl
                    .filter(|&cur| self.material_runs.last().is_none_or(|r| r.usemtl != cur));
                match unused {
                    Some(cur) => self.usemtl[cur] = (name.to_owned(), line),
                    None => {
                        self.usemtl.push((name.to_owned(), line));
                        self.current_usemtl = Some(self.usemtl.len() - 1);
                    }
                }
                Ok(())
            }
            "mtllib" => {
                if self.base_dir.is_none() {
                    return Err(a.err("external files are not allowed here"));
                }
                let names = rest_of_line(text, keyword);
                if !names.contains(char::is_whitespace) {
                    return self.mtllib(&a, names);
                }
                // A line of several names met before is not looked at again
                // (the test below for a file of the whole name is a lookup).
                if !self.new_mtl_name(&a, names)? {
                    return Ok(());
                }
                // OBJ lists several libraries on one line; some exporters
                // write one name with spaces, taken whole when it is a file.
                if self.base_dir.is_some_and(|b| b.join(names).is_file()) {
                    self.read_mtllib(&a, names)
                } else {
                    names.split_whitespace().try_for_each(|file| {
                        self.mtllib(&a, file).map_err(|mut e| {
                            // On the `mtllib` line itself: say how it was read
                            // (with no folder, no file is looked up at all).
                            if e.file.is_none() && self.base_dir.is_some() {
                                e.message.push_str(&format!(
                                    " (the line names several files; no file is named `{names}` either)"
                                ));
                            }
                            e
                        })
                    })
                }
            }
            "l" | "p" | "curv" | "curv2" | "surf" => Err(a.err(format!(
                "OBJ `{keyword}` elements are not supported (only polygon faces `f`)"
            ))),
            _ => Err(a.err(format!("unknown keyword `{keyword}`"))),
        }
    }

    fn camera(&mut self, mut a: Args<'_>) -> Result<(), SceneError> {
        if let Some((_, first)) = &self.camera {
            return Err(a.err(format!(
                "more than one camera (the first is at line {first})"
            )));
        }
        let eye = a.vec3("eye E")?;
        let target = a.vec3("target T")?;
        let up = a.vec3("up U")?;
        let vfov_deg = a.num("VFOV_DEGREES")?;
        let (aperture, focus_distance) = if a.has_more() {
            let ap = a.num("APERTURE")?;
            let fd = a.num("FOCUS_DISTANCE (it must follow APERTURE)")?;
            (ap, Some(fd))
        } else {
            (0.0, None)
        };
        let line = a.line;
        a.end()?;
        self.camera = Some((
            CameraDesc {
                eye,
                target,
                up,
                vfov_deg,
                aperture,
                focus_distance,
            },
            line,
        ));
        Ok(())
    }

    fn check_material_count(&self, a: &Args<'_>) -> Result<(), SceneError> {
        if self.materials.len() >= self.limits.max_materials {
            return Err(a.err(format!(
                "more than {} materials (the limit)",
                self.limits.max_materials
            )));
        }
        Ok(())
    }

    fn material(&mut self, mut a: Args<'_>) -> Result<(), SceneError> {
        self.check_material_count(&a)?;
        let name = a.name("material NAME")?;
        let n = a.next;
        let kind_word = a.token(&format!("material type ({MATERIAL_KINDS})"))?;
        let kind = match kind_word {
            "diffuse" => MaterialKind::Diffuse {
                albedo: a.rgb("albedo")?,
            },
            "mirror" => MaterialKind::Mirror {
                tint: a.rgb("tint")?,
            },
            "glossy" => MaterialKind::Glossy {
                tint: a.rgb("tint")?,
                roughness: a.num("ROUGHNESS")?,
            },
            "emissive" => MaterialKind::Emissive {
                radiance: a.rgb("radiance")?,
            },
            other => {
                return Err(a.err(format!(
                    "unknown material type `{other}` (argument {n}; expected {MATERIAL_KINDS})"
                )));
            }
        };
        let line = a.line;
        a.end()?;
        self.materials.push(MaterialDesc { name, kind });
        self.material_origins.push(Origin::scene(line, "material"));
        self.material_value_origins
            .push(Origin::scene(line, "material"));
        Ok(())
    }

    fn shape(&mut self, mut a: Args<'_>) -> Result<(), SceneError> {
        if self.shapes.len() >= self.limits.max_primitives {
            return Err(a.err(format!(
                "more than {} shapes (the limit)",
                self.limits.max_primitives
            )));
        }
        let shape = match a.keyword {
            "sphere" => ShapeDesc::Sphere {
                center: a.vec3("centre C")?,
                radius: a.num("RADIUS")?,
                material: a.name("MATERIAL")?,
            },
            "plane" => ShapeDesc::Plane {
                point: a.vec3("point P")?,
                normal: a.vec3("normal N")?,
                material: a.name("MATERIAL")?,
            },
            "quad" => ShapeDesc::Quad {
                origin: a.vec3("origin O")?,
                edge1: a.vec3("edge E1")?,
                edge2: a.vec3("edge E2")?,
                material: a.name("MATERIAL")?,
            },
            _ => ShapeDesc::Disc {
                center: a.vec3("centre C")?,
                normal: a.vec3("normal N")?,
                radius: a.num("RADIUS")?,
                material: a.name("MATERIAL")?,
            },
        };
        let line = a.line;
        a.end()?;
        self.shapes.push(shape);
        self.shape_lines.push(line);
        Ok(())
    }

    fn portal(&mut self, mut a: Args<'_>) -> Result<(), SceneError> {
        if self.portals.len() >= self.limits.max_portals {
            return Err(a.err(format!(
                "more than {} portals (the limit)",
                self.limits.max_portals
            )));
        }
        let portal = PortalDesc {
            name: a.name("portal NAME")?,
            center: a.vec3("centre C")?,
            theta: a.num("THETA")?,
            phi: a.num("PHI")?,
            rho: a.num("RHO")?,
            radius: a.num("RADIUS")?,
            link: a.name("LINK")?,
        };
        let line = a.line;
        a.end()?;
        self.portals.push(portal);
        self.portal_lines.push(line);
        Ok(())
    }

    /// `v x y z [w | r g b]`, `vt u v [w]`, `vn x y z`.
    fn vertex(&mut self, mut a: Args<'_>, text: &str) -> Result<(), SceneError> {
        let mut tokens = Vec::with_capacity(6);
        let mut values = Vec::with_capacity(6);
        while let Some(t) = a.tokens.next() {
            if values.len() == 6 {
                return Err(a.err(format!("unexpected extra argument `{t}`")));
            }
            let n = values.len() + 1;
            values.push(parse_obj_float(t).map_err(|m| a.err(format!("argument {n}: {m}")))?);
            tokens.push(t);
        }
        let counter = match a.keyword {
            "v" => {
                match values.len() {
                    3 | 6 => {}
                    4 => {
                        let w = values[3];
                        if w == 0.0 {
                            return Err(a.err("the weight w is zero"));
                        }
                        // Divided as tobj divides, else the infinite
                        // position surfaces later, without this line.
                        if tokens[..3]
                            .iter()
                            .any(|x| !obj_quotient_finite(x, tokens[3]))
                        {
                            return Err(a.err("position divided by w is not finite"));
                        }
                    }
                    n => {
                        return Err(a.err(format!(
                            "expected 3 numbers (x y z), 4 (x y z w) or 6 (x y z r g b), found {n}"
                        )));
                    }
                }
                // Here, not at the first face that uses it (validation sees
                // only the meshes' positions, each at its face's line).
                let w = if values.len() == 4 { values[3] } else { 1.0 };
                let max = crate::scene::validate::MAX_MAGNITUDE;
                if let Some(x) = values[..3].iter().map(|x| x / w).find(|x| x.abs() > max) {
                    return Err(a.err(format!(
                        "position has a coordinate {x:e}, outside -1e150..1e150"
                    )));
                }
                &mut self.n_v
            }
            "vt" => {
                if !(2..=3).contains(&values.len()) {
                    return Err(a.err(format!(
                        "expected 2 or 3 numbers (u v [w]), found {}",
                        values.len()
                    )));
                }
                &mut self.n_vt
            }
            _ => {
                if values.len() != 3 {
                    return Err(a.err(format!(
                        "expected 3 numbers (x y z), found {}",
                        values.len()
                    )));
                }
                &mut self.n_vn
            }
        };
        if *counter >= self.limits.max_vertices {
            return Err(a.err(format!(
                "more than {} `{}` lines (the vertex limit)",
                self.limits.max_vertices, a.keyword
            )));
        }
        *counter += 1;
        // Texture coordinates and normals are counted (a face's indices
        // into them must be valid) but used by nothing: tobj gets neither.
        if a.keyword != "v" {
            return Ok(());
        }
        if tokens.len() == 6 {
            // Vertex colours are ignored, and tobj refuses faces once some
            // vertices have a colour and others not: it gets no colours.
            self.obj_text.push_str("v ");
            self.obj_text.push_str(&tokens[..3].join(" "));
        } else {
            self.obj_text.push_str(text.trim());
        }
        self.obj_text.push('\n');
        Ok(())
    }

    /// `f v1[/vt1[/vn1]] v2... v3...` (at least three corners).
    fn face(&mut self, a: Args<'_>) -> Result<(), SceneError> {
        let mut corners = 0usize;
        for (i, t) in a.tokens.clone().enumerate() {
            // At most four parts: a fourth is already too many, and all
            // of a corner's 2.7e8 slashes made 4.3 GB of parts (a 256 MiB
            // scene sent over HTTP).
            let parts: Vec<&str> = t.splitn(4, '/').collect();
            if parts.len() > 3 {
                return Err(a.err(format!(
                    "corner {} `{t}`: expected v, v/vt, v//vn or v/vt/vn",
                    i + 1
                )));
            }
            let kinds = [
                ("vertex", self.n_v),
                ("texture coordinate", self.n_vt),
                ("normal", self.n_vn),
            ];
            for (k, part) in parts.iter().enumerate() {
                let (what, defined) = kinds[k];
                if part.is_empty() {
                    if k == 0 {
                        return Err(a.err(format!("corner {} `{t}`: missing vertex index", i + 1)));
                    }
                    // Only `v//vn` leaves a part out: `1/`, `1//` and
                    // `1/2/` name an index they do not give.
                    if k == 2 || parts.len() == 2 {
                        return Err(a.err(format!(
                            "corner {} `{t}`: expected v, v/vt, v//vn or v/vt/vn",
                            i + 1
                        )));
                    }
                    continue;
                }
                let idx: i64 = part.parse().map_err(|_| {
                    a.err(format!(
                        "corner {} `{t}`: `{part}` is not a whole number",
                        i + 1
                    ))
                })?;
                let defined_i = i64::try_from(defined).unwrap_or(i64::MAX);
                let ok = if idx > 0 {
                    idx <= defined_i
                } else if idx < 0 {
                    idx.checked_add(defined_i).is_some_and(|r| r >= 0)
                } else {
                    false
                };
                if !ok {
                    return Err(a.err(format!(
                        "corner {} `{t}`: {what} index {idx} is out of range ({defined} defined so far; indices start at 1, negative ones count back)",
                        i + 1
                    )));
                }
            }
            corners += 1;
        }
        if corners < 3 {
            return Err(a.err(format!("a face needs at least 3 corners, found {corners}")));
        }
        let Some(usemtl) = self.current_usemtl else {
            return Err(a.err("face has no material: put `usemtl NAME` before it"));
        };
        let triangles = corners - 2;
        if self.n_triangles.saturating_add(triangles) > self.limits.max_triangles {
            return Err(a.err(format!(
                "more than {} triangles (the limit)",
                self.limits.max_triangles
            )));
        }
        if self.group.is_some() || self.mesh_lines.is_empty() {
            // This face starts a mesh: count it now, not after tobj has
            // built every one of them (48 bytes of model per 12-byte line).
            let (at, kw) = self.group.take().unwrap_or((a.line, "f"));
            if self.mesh_lines.len() >= self.limits.max_meshes {
                return Err(SceneError::at(
                    at,
                    kw,
                    format!("more than {} meshes (the limit)", self.limits.max_meshes),
                ));
            }
            self.mesh_lines.push((at, kw));
        }
        if self.material_runs.last().is_none_or(|r| r.usemtl != usemtl) {
            self.material_runs.push(MaterialRun {
                first_triangle: self.n_triangles,
                usemtl,
            });
        }
        self.face_lines.push((self.n_triangles, a.line));
        self.n_triangles += triangles;
        // Only the position index of each corner: with them, tobj made a
        // vertex per distinct v/vt/vn triple, so a flat-shaded export (a
        // normal per face) came out with three times its vertices, and
        // could pass the vertex limit its positions are far under.
        self.obj_text.push('f');
        for t in a.tokens.clone() {
            self.obj_text.push(' ');
            self.obj_text.push_str(t.split('/').next().unwrap_or(t));
        }
        self.obj_text.push('\n');
        Ok(())
    }

    /// Whether `name` (a library's name, or a whole `mtllib` line of
    /// several) is met for the first time, noting it if so; an error past
    /// the limit of names. Other spellings of the same files (`./a.mtl`,
    /// `b/../a.mtl`) each cost a lookup too: a few per library allowed.
    fn new_mtl_name(&mut self, a: &Args<'_>, name: &str) -> Result<bool, SceneError> {
        if self.mtl_names.contains(name) {
            return Ok(false);
        }
        let max_names = MTL_NAMES_PER_FILE.saturating_mul(self.limits.max_mtl_files);
        if self.mtl_names.len() >= max_names {
            return Err(a.err(format!(
                "more than {max_names} material library names ({MTL_NAMES_PER_FILE} per library)"
            )));
        }
        self.mtl_names.insert(name.to_owned());
        Ok(true)
    }

    /// A library named by `file`, read unless it was named so before.
    fn mtllib(&mut self, a: &Args<'_>, file: &str) -> Result<(), SceneError> {
        if file.is_empty() {
            return Err(a.err("missing file name"));
        }
        if !self.new_mtl_name(a, file)? {
            return Ok(());
        }
        self.read_mtllib(a, file)
    }

    /// Reads the library `file` (inside the scene's folder) once, by its
    /// canonical path, and adds its materials.
    fn read_mtllib(&mut self, a: &Args<'_>, file: &str) -> Result<(), SceneError> {
        let Some(base) = self.base_dir else {
            return Err(a.err("external files are not allowed here"));
        };
        let rel = Path::new(file);
        let mut depth = 0i64;
        for c in rel.components() {
            match c {
                Component::Normal(_) => depth += 1,
                Component::CurDir => {}
                Component::ParentDir => {
                    depth -= 1;
                    if depth < 0 {
                        return Err(a.err(format!("`{file}` escapes the scene folder")));
                    }
                }
                Component::RootDir | Component::Prefix(_) => {
                    return Err(a.err(format!(
                        "`{file}` is an absolute path; material libraries must be inside the scene folder"
                    )));
                }
            }
        }
        if self.canonical_base.is_none() {
            let c = base.canonicalize().map_err(|e| {
                a.err(format!(
                    "cannot resolve the scene folder `{}`: {e}",
                    base.display()
                ))
            })?;
            self.canonical_base = Some(c);
        }
        let joined = base.join(rel);
        let canonical = joined
            .canonicalize()
            .map_err(|e| a.err(format!("cannot open `{file}`: {e}")))?;
        if !self
            .canonical_base
            .as_ref()
            .is_some_and(|b| canonical.starts_with(b))
        {
            return Err(a.err(format!(
                "`{file}` escapes the scene folder (through a symbolic link)"
            )));
        }
        // Opening or reading a FIFO or a device can block for ever.
        match std::fs::metadata(&canonical) {
            Ok(m) if m.is_file() => {}
            Ok(_) => return Err(a.err(format!("`{file}` is not a regular file"))),
            Err(e) => return Err(a.err(format!("cannot open `{file}`: {e}"))),
        }
        if self.mtl_read.contains(&canonical) {
            return Ok(());
        }
        if self.mtl_files >= self.limits.max_mtl_files {
            return Err(a.err(format!(
                "more than {} material libraries (the limit)",
                self.limits.max_mtl_files
            )));
        }
        self.mtl_files += 1;
        self.mtl_read.insert(canonical.clone());
        let text = read_text(&canonical, self.limits.max_mtl_bytes).map_err(|mut e| {
            e.message = format!("`{file}`: {}", e.message);
            if e.line.is_some() {
                e.file = Some(joined.clone());
            } else {
                e.line = Some(a.line);
                e.keyword = Some(a.keyword.to_owned());
            }
            e
        })?;
        let body = strip_bom(&text);
        let room = self
            .limits
            .max_materials
            .saturating_sub(self.materials.len());
        let (blocks, body) = prescan_mtl(body, &joined, a.line, room, self.limits.max_materials)?;
        let loaded = catch_unwind(AssertUnwindSafe(|| {
            tobj::load_mtl_buf(&mut std::io::Cursor::new(body.as_bytes()))
        }));
        let materials = match loaded {
            Ok(Ok((materials, _))) => materials,
            Ok(Err(e)) => return Err(a.err(format!("`{file}`: {e}"))),
            Err(_) => return Err(a.err(format!("`{file}`: the material reader failed"))),
        };
        let mut blocks = blocks.into_iter();
        for m in materials {
            if self.materials.len() >= self.limits.max_materials {
                return Err(a.err(format!(
                    "`{file}` brings the materials above the limit of {}",
                    self.limits.max_materials
                )));
            }
            // tobj returns materials in file order, one per `newmtl`.
            let block = blocks.next().unwrap_or_default();
            let (kind, from) = mtl_kind(&m);
            self.materials.push(MaterialDesc { kind, name: m.name });
            let at = |keyword: &str, line: u32| Origin {
                line: a.line,
                keyword: keyword.to_owned(),
                mtl: Some((joined.clone(), line)),
            };
            self.material_origins.push(at("newmtl", block.newmtl));
            let value = match from {
                MtlColour::Ke => block.ke.map(|l| ("Ke", l)),
                MtlColour::Ks => block.ks.map(|l| ("Ks", l)),
                MtlColour::Kd => block.kd.map(|l| ("Kd", l)),
                MtlColour::Default => None,
            };
            let (keyword, line) = value.unwrap_or(("newmtl", block.newmtl));
            self.material_value_origins.push(at(keyword, line));
        }
        Ok(())
    }

    fn finish(self) -> Result<SceneDesc, SceneError> {
        let Some((camera, _)) = self.camera.clone() else {
            return Err(SceneError::whole(
                "missing camera: a scene needs exactly one `camera` line",
            ));
        };
        let meshes = self.build_meshes()?;
        let desc = SceneDesc {
            camera,
            defaults: SceneDefaults {
                width: self.resolution.map(|r| r.0),
                height: self.resolution.map(|r| r.1),
                samples: self.samples.map(|s| s.0),
            },
            background: self.background.map_or([0.0; 3], |b| b.0),
            materials: self.materials.clone(),
            shapes: self.shapes.clone(),
            meshes,
            point_lights: self.point_lights.clone(),
            portals: self.portals.clone(),
        };

        // Every problem, with where it is; report the earliest.
        let mut problems: Vec<(Origin, String)> = Vec::new();
        let known: std::collections::HashSet<&str> =
            desc.materials.iter().map(|m| m.name.as_str()).collect();
        if let Some((name, line)) = self
            .usemtl_names
            .iter()
            .filter(|(n, _)| !known.contains(n.as_str()))
            .min_by_key(|(_, line)| **line)
        {
            problems.push((
                Origin::scene(*line, "usemtl"),
                format!("unknown material `{name}`"),
            ));
        }
        // The earliest of them all: the first hundred in the checker's
        // order (camera, materials, shapes...) may all come after it.
        let mut earliest: Option<(Origin, String)> = None;
        let starts = MeshStarts::of(&desc);
        validate_each(&desc, self.limits, &mut |e| {
            let found = self.locate(&starts, &e);
            if earliest
                .as_ref()
                .is_none_or(|(o, _)| found.0.sort_key() < o.sort_key())
            {
                earliest = Some(found);
            }
        });
        problems.extend(earliest);
        match problems.into_iter().min_by_key(|(o, _)| o.sort_key()) {
            Some((origin, message)) => Err(origin.error(message)),
            None => Ok(desc),
        }
    }

    /// Maps a validation error to the line of the item at fault.
    fn locate(&self, starts: &MeshStarts, e: &ValidationError) -> (Origin, String) {
        let mut message = e.message.clone();
        if let Some(r) = e.related.as_ref().and_then(|r| self.origin(starts, r)) {
            message.push_str(&format!(" (see {})", r.describe()));
        }
        match self.origin(starts, &e.item) {
            Some(o) => (o, message),
            // Only whole-scene counts have no line; the parser enforces those
            // limits while reading, so this is a fallback.
            None => (Origin::scene(0, "scene"), message),
        }
    }

    fn origin(&self, starts: &MeshStarts, item: &Item) -> Option<Origin> {
        let at = |lines: &[u32], i: usize, kw: &str| lines.get(i).map(|l| Origin::scene(*l, kw));
        match item {
            Item::Scene => None,
            Item::Camera => self.camera.as_ref().map(|c| Origin::scene(c.1, "camera")),
            Item::Resolution => self.resolution.map(|r| Origin::scene(r.2, "resolution")),
            Item::Samples => self.samples.map(|s| Origin::scene(s.1, "samples")),
            Item::Background => self.background.map(|b| Origin::scene(b.1, "background")),
            Item::Material { index, .. } => self.material_origins.get(*index).cloned(),
            Item::MaterialValue { index, .. } => self.material_value_origins.get(*index).cloned(),
            Item::Shape { index, kind } => at(&self.shape_lines, *index, kind),
            Item::PointLight { index } => at(&self.point_light_lines, *index, "pointlight"),
            Item::Portal { index, .. } => at(&self.portal_lines, *index, "portal"),
            Item::Mesh { index, .. } => self
                .mesh_lines
                .get(*index)
                .map(|&(line, kw)| Origin::scene(line, kw)),
            Item::MeshTriangle { mesh, triangle } => {
                self.face_origin(starts.first(*mesh)? + triangle)
            }
            Item::MeshVertex { mesh, vertex } => {
                let m = starts.desc.meshes.get(*mesh)?;
                let v = u32::try_from(*vertex).ok()?;
                let t = m.triangles.iter().position(|t| t.contains(&v)).unwrap_or(0);
                self.face_origin(starts.first(*mesh)? + t)
            }
            Item::MeshMaterial { mesh, triangle, .. } | Item::MeshMaterialOf { mesh, triangle } => {
                let g = starts.first(*mesh)? + triangle;
                let i = self
                    .material_runs
                    .partition_point(|r| r.first_triangle <= g)
                    .checked_sub(1)?;
                let run = self.material_runs.get(i)?;
                let (_, line) = self.usemtl.get(run.usemtl)?;
                Some(Origin::scene(*line, "usemtl"))
            }
        }
    }

    fn face_origin(&self, triangle: usize) -> Option<Origin> {
        let i = self
            .face_lines
            .partition_point(|(t, _)| *t <= triangle)
            .checked_sub(1)?;
        self.face_lines.get(i).map(|(_, l)| Origin::scene(*l, "f"))
    }

    /// Builds the meshes from the checked mesh lines with tobj.
    fn build_meshes(&self) -> Result<Vec<MeshDesc>, SceneError> {
        if self.n_triangles == 0 {
            return Ok(Vec::new());
        }
        let first_face = self.face_lines.first().map_or(0, |f| f.1);
        let fail = |m: String| SceneError::at(first_face, "f", m);
        let options = tobj::LoadOptions {
            triangulate: true,
            single_index: true,
            ..Default::default()
        };
        let loaded = catch_unwind(AssertUnwindSafe(|| {
            let mut reader = std::io::Cursor::new(self.obj_text.as_bytes());
            // Material libraries were read (and checked) line by line already,
            // and `usemtl` is tracked here, so tobj gets neither.
            tobj::load_obj_buf(&mut reader, &options, |_| Ok(Default::default()))
        }));
        let models = match loaded {
            Ok(Ok((models, _))) => models,
            Ok(Err(e)) => return Err(fail(format!("cannot read the meshes: {e}"))),
            Err(_) => return Err(fail("cannot read the meshes: the OBJ reader failed".into())),
        };
        let mut meshes = Vec::new();
        let mut global = 0usize;
        let mut run = 0usize;
        for (i, model) in models.into_iter().enumerate() {
            let mesh = model.mesh;
            if mesh.indices.is_empty() {
                continue;
            }
            let positions: Vec<[f64; 3]> = mesh
                .positions
                .chunks_exact(3)
                .map(|p| rgb_of([p[0], p[1], p[2]]))
                .collect();
            let triangles: Vec<[u32; 3]> = mesh
                .indices
                .chunks_exact(3)
                .map(|t| [t[0], t[1], t[2]])
                .collect();
            // The mesh's palette: each `usemtl` name once, in order of first
            // use ("" for faces before any, which validation refuses).
            let mut materials: Vec<String> = Vec::new();
            let mut palette_of: std::collections::HashMap<&str, u32> =
                std::collections::HashMap::new();
            let mut material_of = Vec::with_capacity(triangles.len());
            for _ in 0..triangles.len() {
                while self
                    .material_runs
                    .get(run + 1)
                    .is_some_and(|r| r.first_triangle <= global)
                {
                    run += 1;
                }
                let name = self
                    .material_runs
                    .get(run)
                    .and_then(|r| self.usemtl.get(r.usemtl))
                    .map_or("", |u| u.0.as_str());
                let index = *palette_of.entry(name).or_insert_with(|| {
                    materials.push(name.to_owned());
                    // At most one name per triangle, counted in 32 bits.
                    u32::try_from(materials.len() - 1).unwrap_or(u32::MAX)
                });
                material_of.push(index);
                global += 1;
            }
            let name = if model.name.is_empty() {
                format!("mesh{i}")
            } else {
                model.name
            };
            meshes.push(MeshDesc {
                name,
                positions,
                triangles,
                materials,
                material_of,
            });
        }
        if global != self.n_triangles {
            return Err(fail(format!(
                "internal error: the OBJ reader made {global} triangles, expected {}",
                self.n_triangles
            )));
        }
        Ok(meshes)
    }
}

/// A scene and the global index of each mesh's first triangle, summed
/// once: a file of many meshes may have an error in every one, and summing
/// per error made finding the first of them quadratic (100 000 one-triangle
/// meshes took 14 s).
struct MeshStarts<'a> {
    desc: &'a SceneDesc,
    starts: Vec<usize>,
}

impl<'a> MeshStarts<'a> {
    fn of(desc: &'a SceneDesc) -> Self {
        let starts = desc
            .meshes
            .iter()
            .scan(0usize, |sum, m| {
                let first = *sum;
                *sum += m.triangles.len();
                Some(first)
            })
            .collect();
        MeshStarts { desc, starts }
    }

    /// Global index of the first triangle of mesh `index`.
    fn first(&self, index: usize) -> Option<usize> {
        self.starts.get(index).copied()
    }
}

/// The `.mtl` statement a material's kind and colour come from.
#[derive(Debug, Clone, Copy)]
enum MtlColour {
    Ke,
    Ks,
    Kd,
    /// No `Kd`: the MTL default grey.
    Default,
}

/// How an `.mtl` material maps to ours: non-zero `Ke` is emissive, else
/// non-zero `Ks` is a mirror tinted `Ks` unless `illum` turns reflection
/// off, else diffuse with albedo `Kd` (0.8 grey when `Kd` is absent, the
/// MTL default).
fn mtl_kind(m: &tobj::Material) -> (MaterialKind, MtlColour) {
    let non_zero = |c: Rgb| c.iter().any(|x| *x != 0.0);
    if let Some(ke) = m.emissive.map(rgb_of).filter(|c| non_zero(*c)) {
        (MaterialKind::Emissive { radiance: ke }, MtlColour::Ke)
    } else if let Some(ks) = m
        .specular
        .map(rgb_of)
        .filter(|c| non_zero(*c) && reflects(m.illumination_model))
    {
        (MaterialKind::Mirror { tint: ks }, MtlColour::Ks)
    } else if let Some(kd) = m.diffuse.map(rgb_of) {
        (MaterialKind::Diffuse { albedo: kd }, MtlColour::Kd)
    } else {
        (
            MaterialKind::Diffuse { albedo: [0.8; 3] },
            MtlColour::Default,
        )
    }
}

/// Whether `Ks` is a reflection under illumination model `illum`. Models
/// 0 to 2 have none: in model 2, `Ks` colours a Phong highlight, and
/// Blender writes `illum 2` with `Ks 0.5` for every non-metallic material,
/// which read as a mirror made half of a scene mirrors. Models 3 and up
/// reflect (3 and 8 are "reflection on"; of the glass models 4 to 7 and
/// 9, the reflection is the part a mirror models), and so does a block
/// that names no model: there `Ks` is what a hand-written library means
/// by a mirror.
fn reflects(illum: Option<u8>) -> bool {
    illum.is_none_or(|i| i >= 3)
}

/// One `newmtl` block of an `.mtl` file: its line, and the line of the last
/// `Kd`, `Ks` and `Ke` in it (tobj keeps the last of each).
#[derive(Debug, Clone, Copy, Default)]
struct MtlBlock {
    newmtl: u32,
    kd: Option<u32>,
    ks: Option<u32>,
    ke: Option<u32>,
}

/// Checks the `.mtl` lines tobj would fail (or panic) on, or would ignore
/// (statements before the first `newmtl`), with their line numbers; returns
/// each `newmtl` block, in order, and refuses more than `room` of them (the
/// materials the scene may still have, of `max_materials`). Also returns
/// the text to give tobj, line for line: comments cut off (`#` starts one
/// anywhere, as in scene files; tobj kept `newmtl red # note` as the name)
/// a colour of one value written out as three (the MTL form `Kd r`
/// means `Kd r r r`; tobj panics on it), and every statement but those
/// that make a material (colours, `Ns`, `Ni`, `d`, `illum`) blank.
fn prescan_mtl(
    text: &str,
    file: &Path,
    mtllib_line: u32,
    room: usize,
    max_materials: usize,
) -> Result<(Vec<MtlBlock>, String), SceneError> {
    let mut blocks: Vec<MtlBlock> = Vec::new();
    let mut clean = String::with_capacity(text.len());
    for (i, raw) in text.lines().enumerate() {
        let line = u32::try_from(i + 1).unwrap_or(u32::MAX);
        if let Some(e) = SceneError::stray_line_break(Some(file), line, raw) {
            return Err(e);
        }
        let raw = raw.split('#').next().unwrap_or_default().trim_end();
        let mut words = raw.split_whitespace();
        let Some(keyword) = words.next() else {
            clean.push('\n');
            continue;
        };
        let err = |m: String| SceneError {
            file: Some(file.to_path_buf()),
            line: Some(line),
            keyword: Some(keyword.to_owned()),
            message: format!("{m} (material library of `mtllib` at line {mtllib_line})"),
        };
        if blocks.is_empty() && keyword != "newmtl" {
            return Err(err(
                "statement before the first `newmtl`: each statement belongs to the material named above it".into(),
            ));
        }
        match keyword {
            "newmtl" => {
                if rest_of_line(raw, keyword).is_empty() {
                    return Err(err("missing material name".into()));
                }
                // Counted here, before the reader builds every one of them
                // (16 MiB of `newmtl` lines took 900 MB there).
                if blocks.len() >= room {
                    return Err(err(format!(
                        "this material brings the scene's materials above the limit of {max_materials}"
                    )));
                }
                blocks.push(MtlBlock {
                    newmtl: line,
                    ..MtlBlock::default()
                });
            }
            "Ka" | "Kd" | "Ks" | "Ke" => {
                let values: Vec<&str> = words.by_ref().take(3).collect();
                if let [r] = values[..] {
                    parse_obj_float(r).map_err(|m| err(format!("red: {m}")))?;
                    clean.push_str(&format!("{keyword} {r} {r} {r}\n"));
                    set_colour_line(&mut blocks, keyword, line);
                    continue;
                }
                for (n, what) in ["red", "green", "blue"].iter().enumerate() {
                    let Some(t) = values.get(n) else {
                        return Err(err(format!("missing {what} (argument {})", n + 1)));
                    };
                    parse_obj_float(t).map_err(|m| err(format!("{what}: {m}")))?;
                }
                no_extra(&mut words).map_err(err)?;
                set_colour_line(&mut blocks, keyword, line);
            }
            "Ns" | "Ni" | "d" => {
                let Some(t) = words.next() else {
                    return Err(err("missing value (argument 1)".into()));
                };
                parse_obj_float(t).map_err(err)?;
                no_extra(&mut words).map_err(err)?;
            }
            "illum" => {
                let t = words.next().unwrap_or("");
                if t.parse::<u8>().is_err() {
                    return Err(err(format!(
                        "expected an illumination model 0..255, found `{t}`"
                    )));
                }
                no_extra(&mut words).map_err(err)?;
            }
            k if (k.starts_with("map_") || k == "bump")
                && rest_of_line(raw, keyword).is_empty() =>
            {
                return Err(err("missing texture file name".into()));
            }
            // Given to tobj as a blank line: it keeps every statement it
            // does not know by keyword (a 16 MiB library of distinct ones
            // made about 250 MB), and no other statement makes a material.
            _ => {
                clean.push('\n');
                continue;
            }
        }
        clean.push_str(raw);
        clean.push('\n');
    }
    Ok((blocks, clean))
}

/// An error for a value past the statement's last (`Kd 0.5 0.5 0.5 9`): it
/// was ignored, where the same on a scene's `material` line is refused.
fn no_extra<'t>(words: &mut impl Iterator<Item = &'t str>) -> Result<(), String> {
    match words.next() {
        Some(t) => Err(format!("unexpected extra argument `{t}`")),
        None => Ok(()),
    }
}

/// Notes that the last block's `keyword` colour (tobj keeps the last of
/// each) is given at `line`.
fn set_colour_line(blocks: &mut [MtlBlock], keyword: &str, line: u32) {
    if let Some(b) = blocks.last_mut() {
        match keyword {
            "Kd" => b.kd = Some(line),
            "Ks" => b.ks = Some(line),
            "Ke" => b.ke = Some(line),
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINI: &str =
        "camera 0 1 5  0 1 0  0 1 0  40\nmaterial w diffuse 0.8 0.8 0.8\nsphere 0 1 0 1 w\n";

    /// The `.mtl` text tobj is given holds, line for line, only the
    /// statements that make a material: tobj keeps every other statement
    /// by keyword (a 16 MiB library of distinct ones made about 250 MB).
    #[test]
    fn an_mtl_reader_gets_only_the_statements_that_make_a_material() {
        let text = "newmtl a # note\nk1 x\nKd 0.5\nmap_Kd a.png\nPr 0.2\nillum 2\n";
        let (blocks, clean) = prescan_mtl(text, Path::new("m.mtl"), 1, 10, 10).expect("a library");
        assert_eq!(blocks.len(), 1);
        assert_eq!(clean, "newmtl a\n\nKd 0.5 0.5 0.5\n\n\nillum 2\n");
    }

    #[test]
    fn mini_parses() {
        let d = parse_str(MINI, None);
        assert!(d.is_ok(), "{d:?}");
    }

    #[test]
    fn display_has_all_parts() {
        let e = SceneError {
            file: Some(PathBuf::from("scenes/x.obj")),
            line: Some(12),
            keyword: Some("portal".into()),
            message: "linked to missing portal `b`".into(),
        };
        assert_eq!(
            e.to_string(),
            "scenes/x.obj:12: portal: linked to missing portal `b`"
        );
        let e = SceneError::whole("missing camera");
        assert_eq!(e.to_string(), "missing camera");
    }

    #[test]
    fn mesh_material_maps_to_usemtl_line() {
        let text = format!("{MINI}v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl nope\nf 1 2 3\n");
        let e = parse_str(&text, None).err();
        assert_eq!(e.as_ref().and_then(|e| e.line), Some(7), "{e:?}");
    }

    /// A name no material can have is refused on its `usemtl` line, before
    /// the faces that follow copy it per triangle.
    #[test]
    fn usemtl_names_are_checked_on_their_line() {
        for (name, says) in [
            ("m".repeat(300), "longer than 256 bytes"),
            ("two words".to_owned(), "whitespace"),
        ] {
            let text = format!("{MINI}v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl {name}\nf 1 2 3\n");
            let e = parse_str(&text, None).err();
            let at = e.as_ref().map(|e| (e.line, e.keyword.as_deref()));
            assert_eq!(at, Some((Some(7), Some("usemtl"))), "{e:?}");
            assert!(e.is_some_and(|e| e.message.contains(says)), "{name}");
        }
    }

    #[test]
    fn the_mesh_limit_stops_at_the_line_that_passes_it() {
        // Counted only after tobj had built every mesh: 230 MB for a
        // 4.8 MB file of `o a` / `f 1 2 3` pairs before the error.
        let limits = Limits {
            max_meshes: 3,
            ..Limits::default()
        };
        let mut text = format!("{MINI}v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl w\nf 1 2 3\n");
        text.push_str("o a\nf 1 2 3\ng\ng b\nf 1 2 3\nf 1 2 3\n");
        let d = parse_str_with_limits(&text, None, &limits);
        // The unnamed mesh, `a` and `b` (an empty group makes none).
        assert!(d.as_ref().is_ok_and(|d| d.meshes.len() == 3), "{d:?}");
        text.push_str("o c\n# nothing yet\nf 1 2 3\n");
        let e = parse_str_with_limits(&text, None, &limits).err();
        let at = e.as_ref().map(|e| (e.line, e.keyword.as_deref()));
        assert_eq!(at, Some((Some(15), Some("o"))), "{e:?}");
    }

    #[test]
    fn a_mesh_is_reported_at_the_line_that_names_it() {
        let long = "x".repeat(300);
        let text = format!("{MINI}v 0 0 0\nv 1 0 0\nv 0 1 0\no {long}\nusemtl w\nf 1 2 3\n");
        let e = parse_str(&text, None).err();
        let at = e.as_ref().map(|e| (e.line, e.keyword.as_deref()));
        assert_eq!(at, Some((Some(7), Some("o"))), "{e:?}");
    }

    #[test]
    fn a_leading_byte_order_mark_is_skipped() {
        // It was read as part of the first keyword: "unknown keyword
        // '\u{feff}camera'".
        let d = parse_str(&format!("\u{feff}{MINI}"), None);
        assert!(d.is_ok(), "{d:?}");
        let json = d.ok().and_then(|d| serde_json::to_string(&d).ok());
        let d = json.map(|j| parse_json(&format!("\u{feff}{j}")));
        assert!(d.as_ref().is_some_and(Result::is_ok), "{d:?}");
        // Only at the start.
        let e = parse_str(&format!("{MINI}\u{feff}sphere 0 1 0 1 w\n"), None).err();
        assert_eq!(e.and_then(|e| e.line), Some(4));
    }

    #[test]
    fn vertex_colours_may_be_on_some_vertices_only() {
        // tobj failed with "face vertex color index out of bounds".
        let text =
            format!("{MINI}v 0 0 0 1 1 1\nv 1 0 0\nv 0 1 0 0.5 0.5 0.5\nusemtl w\nf 1 2 3\n");
        let d = parse_str(&text, None);
        assert!(d.as_ref().is_ok_and(|d| d.meshes.len() == 1), "{d:?}");
        let text = format!("{MINI}v 1 0 0\nv 0 0 0 1 1 1\nv 0 1 0\nusemtl w\nf 1 2 3\n");
        let d = parse_str(&text, None);
        assert!(d.as_ref().is_ok_and(|d| d.meshes.len() == 1), "{d:?}");
    }

    #[test]
    fn weight_is_divided_as_tobj_divides_on_the_v_line() {
        // 1e600 is not finite (in tobj's f64).
        let text = format!("{MINI}v 1e300 0 0 1e-300\nv 1 0 0\nv 0 1 0\nusemtl w\nf 1 2 3\n");
        let e = parse_str(&text, None).err();
        assert_eq!(e.as_ref().and_then(|e| e.line), Some(4), "{e:?}");
        assert!(
            e.as_ref()
                .is_some_and(|e| e.message.contains("divided by w")),
            "{e:?}"
        );
        let text = format!("{MINI}v 2 0 0 0.5\nv 1 0 0\nv 0 1 0\nusemtl w\nf 1 2 3\n");
        let d = parse_str(&text, None);
        let x = d.as_ref().ok().map(|d| d.meshes[0].positions[0][0]);
        assert_eq!(x, Some(4.0), "{d:?}");
    }

    #[test]
    fn quads_triangulate_with_materials() {
        let text = format!(
            "{MINI}o box\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nusemtl w\nf 1 2 3 4\nf -4 -3 -2\n"
        );
        let d = parse_str(&text, None);
        let Ok(d) = d else {
            panic!("{d:?}");
        };
        assert_eq!(d.meshes.len(), 1);
        assert_eq!(d.meshes[0].triangles.len(), 3);
        assert_eq!(d.meshes[0].materials, vec!["w"]);
        assert_eq!(d.meshes[0].material_of, vec![0; 3]);
        assert_eq!(d.meshes[0].name, "box");
    }
}
