//! PLY point clouds (ASCII and binary little-endian) to and from [`PointCloud`].
//!
//! Reading: the `vertex` element must have scalar `x`, `y`, `z` properties (any numeric type,
//! any order); `nx ny nz` (normals) and `vx vy vz` (per-vertex viewpoint: the centre of a
//! camera that saw the point) are optional, all three or none. Without viewpoints each
//! point's viewpoint is the point itself, i.e. unknown (see [`PointCloud::without_viewpoints`]).
//! Other vertex properties, including lists, are skipped by their declared types; elements
//! before `vertex` and after it (faces, edges) are skipped the same way, so a file cut short
//! inside its faces is refused as truncated, whatever its vertex count.
//! Normals are taken as written (not renormalised). `binary_big_endian` is refused as
//! unsupported. Coordinates, normals and viewpoints must be finite.
//!
//! Writing: doubles, so values round-trip exactly; normals when the cloud has them,
//! viewpoints unless every viewpoint equals its point.

use std::path::Path;

use nalgebra::{Point3, Vector3};

use super::cursor::Cursor;
use super::text::{clip, push_f64, utf8};
use super::{read_file, write_file, FormatError};
use crate::geometry::cloud::PointCloud;

/// How [`write_ply`] encodes the vertex data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyEncoding {
    Ascii,
    BinaryLittleEndian,
}

/// Longest header accepted (hostile input could otherwise make us scan forever for
/// `end_header`), and most properties per element.
const MAX_HEADER_BYTES: usize = 1 << 20;
const MAX_PROPERTIES: usize = 1024;

/// Name used in errors for in-memory PLY data.
const BYTES_NAME: &str = "PLY data";

/// Reads a PLY file.
pub fn read_ply(path: &Path) -> Result<PointCloud, FormatError> {
    let data = read_file(path)?;
    read_ply_named(&data, &path.display().to_string())
}

/// Reads PLY data from memory (errors name the file "PLY data").
pub fn read_ply_bytes(data: &[u8]) -> Result<PointCloud, FormatError> {
    read_ply_named(data, BYTES_NAME)
}

/// Encodes a cloud as PLY.
pub fn write_ply_bytes(cloud: &PointCloud, encoding: PlyEncoding) -> Vec<u8> {
    write_ply_bytes_labelled(cloud, encoding, None)
}

/// A per-vertex integer written after the other properties, e.g. which map a point of a
/// merged component came from.
#[derive(Debug, Clone, Copy)]
pub struct VertexLabel<'a> {
    /// Property name (`uint`).
    pub name: &'a str,
    /// One value per vertex.
    pub values: &'a [u32],
    /// Header comments that say what the values mean, one line each (no newlines).
    pub comments: &'a [String],
}

/// [`write_ply_bytes`] with an extra per-vertex `uint` property; `label.values` must have
/// one value per point (otherwise the label is left out). Readers that do not know the
/// property skip it, as this module's reader does.
pub fn write_ply_bytes_labelled(
    cloud: &PointCloud,
    encoding: PlyEncoding,
    label: Option<VertexLabel<'_>>,
) -> Vec<u8> {
    let _span = tracing::debug_span!("encode_ply", points = cloud.len()).entered();
    let label = label.filter(|l| l.values.len() == cloud.len());
    let with_viewpoints = cloud.points() != cloud.viewpoints();
    let normals = cloud.normals();
    let mut header = String::from("ply\n");
    header.push_str(match encoding {
        PlyEncoding::Ascii => "format ascii 1.0\n",
        PlyEncoding::BinaryLittleEndian => "format binary_little_endian 1.0\n",
    });
    header.push_str("comment colabsfm point cloud\n");
    for c in label.iter().flat_map(|l| l.comments) {
        header.push_str(&format!("comment {}\n", c.replace(['\n', '\r'], " ")));
    }
    header.push_str(&format!("element vertex {}\n", cloud.len()));
    let mut names = vec!["x", "y", "z"];
    if normals.is_some() {
        names.extend(["nx", "ny", "nz"]);
    }
    if with_viewpoints {
        names.extend(["vx", "vy", "vz"]);
    }
    for n in &names {
        header.push_str(&format!("property double {n}\n"));
    }
    if let Some(l) = &label {
        header.push_str(&format!("property uint {}\n", l.name));
    }
    header.push_str("end_header\n");

    let values = |i: usize| {
        let p = cloud.points()[i];
        let mut v = vec![p.x, p.y, p.z];
        if let Some(n) = normals {
            v.extend(n[i].iter());
        }
        if with_viewpoints {
            v.extend(cloud.viewpoints()[i].iter());
        }
        v
    };
    match encoding {
        PlyEncoding::Ascii => {
            let mut body = header;
            body.reserve(cloud.len() * names.len() * 20);
            for i in 0..cloud.len() {
                for (k, v) in values(i).into_iter().enumerate() {
                    if k > 0 {
                        body.push(' ');
                    }
                    push_f64(&mut body, v);
                }
                if let Some(l) = &label {
                    body.push_str(&format!(" {}", l.values[i]));
                }
                body.push('\n');
            }
            body.into_bytes()
        }
        PlyEncoding::BinaryLittleEndian => {
            let mut out = header.into_bytes();
            out.reserve(cloud.len() * names.len() * 8);
            for i in 0..cloud.len() {
                for v in values(i) {
                    out.extend_from_slice(&v.to_le_bytes());
                }
                if let Some(l) = &label {
                    out.extend_from_slice(&l.values[i].to_le_bytes());
                }
            }
            out
        }
    }
}

/// Writes a cloud as a PLY file.
pub fn write_ply(
    path: &Path,
    cloud: &PointCloud,
    encoding: PlyEncoding,
) -> Result<(), FormatError> {
    let _span = tracing::info_span!("write_ply", path = %path.display()).entered();
    write_file(path, &write_ply_bytes(cloud, encoding))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }

    fn read(self, c: &mut Cursor<'_>, what: &str) -> Result<f64, FormatError> {
        Ok(match self {
            Scalar::I8 => f64::from(c.i8(what)?),
            Scalar::U8 => f64::from(c.u8(what)?),
            Scalar::I16 => f64::from(c.i16(what)?),
            Scalar::U16 => f64::from(c.u16(what)?),
            Scalar::I32 => f64::from(c.i32(what)?),
            Scalar::U32 => f64::from(c.u32(what)?),
            Scalar::F32 => f64::from(c.f32(what)?),
            Scalar::F64 => c.f64(what)?,
        })
    }
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug)]
struct Element {
    name: String,
    count: u64,
    line: usize,
    properties: Vec<Property>,
}

impl Element {
    /// Fewest bytes one instance can take in binary (lists at their shortest: zero items).
    fn min_binary_bytes(&self) -> usize {
        self.properties
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => s.size(),
                Kind::List { count, .. } => count.size(),
            })
            .sum()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Encoding {
    Ascii,
    BinaryLe,
    BinaryBe,
}

struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    /// Byte offset of the body.
    body_start: usize,
    /// Number of header lines (the body starts on the next line).
    lines: usize,
}

/// One header line being parsed: the file's name and the line's number (from 1), for errors.
#[derive(Clone, Copy)]
struct HeaderLine<'a> {
    file: &'a str,
    line: usize,
}

impl HeaderLine<'_> {
    fn err(self, problem: String) -> FormatError {
        FormatError::Text {
            file: self.file.to_string(),
            line: self.line,
            problem,
        }
    }
}

/// The tokens of a header line after its keyword.
type HeaderTokens<'t> = std::str::SplitAsciiWhitespace<'t>;

fn parse_header(file: &str, data: &[u8]) -> Result<Header, FormatError> {
    let mut pos = 0;
    let mut line_no = 0;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        if pos >= data.len() || pos > MAX_HEADER_BYTES {
            return Err(unterminated_header(file, pos, line_no));
        }
        let raw = next_line(data, &mut pos);
        line_no += 1;
        let at = HeaderLine {
            file,
            line: line_no,
        };
        let line = String::from_utf8_lossy(raw);
        let mut tok = line.split_ascii_whitespace();
        let keyword = tok.next().unwrap_or("");
        if line_no == 1 {
            if line.trim_end() != "ply" {
                return Err(at.err("not a PLY file: first line is not 'ply'".into()));
            }
            continue;
        }
        match keyword {
            "" | "comment" | "obj_info" => {}
            "format" => encoding = Some(parse_format(at, encoding, &mut tok)?),
            "element" => parse_element(at, &mut elements, &mut tok)?,
            "property" => parse_property(at, &mut elements, &mut tok)?,
            "end_header" => break,
            other => {
                return Err(at.err(format!("unknown header keyword '{}'", clip(other))));
            }
        }
    }
    let at = HeaderLine {
        file,
        line: line_no,
    };
    let encoding = encoding.ok_or_else(|| at.err("header has no format line".into()))?;
    Ok(Header {
        encoding,
        elements,
        body_start: pos,
        lines: line_no,
    })
}

/// The error for a header that ends, or passes [`MAX_HEADER_BYTES`], at byte `pos` after
/// `line_no` lines without an `end_header` line.
fn unterminated_header(file: &str, pos: usize, line_no: usize) -> FormatError {
    let problem = if pos > MAX_HEADER_BYTES {
        format!("no end_header within the first {MAX_HEADER_BYTES} bytes")
    } else {
        "truncated header: no end_header line".to_string()
    };
    HeaderLine {
        file,
        line: line_no.max(1),
    }
    .err(problem)
}

/// The line of `data` starting at byte `pos` (which must be in range), without its `\n` or
/// `\r\n`; moves `pos` to the next line's start (or the end of `data`).
fn next_line<'d>(data: &'d [u8], pos: &mut usize) -> &'d [u8] {
    let end = data[*pos..]
        .iter()
        .position(|&b| b == b'\n')
        .map_or(data.len(), |i| *pos + i);
    let raw = &data[*pos..end];
    *pos = (end + 1).min(data.len());
    raw.strip_suffix(b"\r").unwrap_or(raw)
}

/// A `format` line's encoding; refuses a second format line (`seen` is the first one's).
fn parse_format(
    at: HeaderLine<'_>,
    seen: Option<Encoding>,
    tok: &mut HeaderTokens<'_>,
) -> Result<Encoding, FormatError> {
    if seen.is_some() {
        return Err(at.err("second format line".into()));
    }
    Ok(match tok.next() {
        Some("ascii") => Encoding::Ascii,
        Some("binary_little_endian") => Encoding::BinaryLe,
        Some("binary_big_endian") => Encoding::BinaryBe,
        other => return Err(at.err(format!("unknown format '{}'", clip(other.unwrap_or(""))))),
    })
}

/// An `element NAME COUNT` line: appends the element, without properties yet.
fn parse_element(
    at: HeaderLine<'_>,
    elements: &mut Vec<Element>,
    tok: &mut HeaderTokens<'_>,
) -> Result<(), FormatError> {
    let name = tok
        .next()
        .ok_or_else(|| at.err("element without a name".into()))?;
    let count = tok
        .next()
        .and_then(|c| c.parse::<u64>().ok())
        .ok_or_else(|| at.err(format!("element '{}' needs a count", clip(name))))?;
    if elements.len() >= MAX_PROPERTIES {
        return Err(at.err("too many elements".into()));
    }
    elements.push(Element {
        name: name.to_string(),
        count,
        line: at.line,
        properties: Vec::new(),
    });
    Ok(())
}

/// A `property TYPE NAME` or `property list COUNT_TYPE ITEM_TYPE NAME` line: appends the
/// property to the last element.
fn parse_property(
    at: HeaderLine<'_>,
    elements: &mut [Element],
    tok: &mut HeaderTokens<'_>,
) -> Result<(), FormatError> {
    let Some(element) = elements.last_mut() else {
        return Err(at.err("property before any element".into()));
    };
    if element.properties.len() >= MAX_PROPERTIES {
        return Err(at.err(format!("more than {MAX_PROPERTIES} properties")));
    }
    let ty = tok.next().unwrap_or("");
    let scalar = |t: Option<&str>| {
        let t = t.unwrap_or("");
        Scalar::parse(t).ok_or_else(|| at.err(format!("unknown property type '{}'", clip(t))))
    };
    let kind = if ty == "list" {
        let count = scalar(tok.next())?;
        let item = scalar(tok.next())?;
        if !count.is_integer() {
            return Err(at.err("list count type must be an integer type".into()));
        }
        Kind::List { count, item }
    } else {
        Kind::Scalar(scalar(Some(ty))?)
    };
    let name = tok
        .next()
        .ok_or_else(|| at.err("property without a name".into()))?;
    element.properties.push(Property {
        name: name.to_string(),
        kind,
    });
    Ok(())
}

/// Where each role's value sits among the vertex properties.
struct Layout {
    xyz: [usize; 3],
    normal: Option<[usize; 3]>,
    viewpoint: Option<[usize; 3]>,
    /// Per property: its role name when it must be finite.
    checked: Vec<bool>,
}

fn vertex_layout(file: &str, v: &Element) -> Result<Layout, FormatError> {
    let err = |problem: String| FormatError::Text {
        file: file.to_string(),
        line: v.line,
        problem,
    };
    let find = |name: &str| -> Result<Option<usize>, FormatError> {
        let mut hits = v
            .properties
            .iter()
            .enumerate()
            .filter(|(_, p)| p.name == name);
        let Some((i, p)) = hits.next() else {
            return Ok(None);
        };
        if hits.next().is_some() {
            return Err(err(format!("vertex property '{name}' declared twice")));
        }
        if matches!(p.kind, Kind::List { .. }) {
            return Err(err(format!(
                "vertex property '{name}' is a list, expected a number"
            )));
        }
        Ok(Some(i))
    };
    let triple = |names: [&str; 3], required: bool| -> Result<Option<[usize; 3]>, FormatError> {
        let found = [find(names[0])?, find(names[1])?, find(names[2])?];
        match found {
            [Some(a), Some(b), Some(c)] => Ok(Some([a, b, c])),
            [None, None, None] if !required => Ok(None),
            _ => Err(err(format!(
                "vertex needs all of {} (found {})",
                names.join(", "),
                names
                    .iter()
                    .zip(found)
                    .filter(|(_, f)| f.is_some())
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", ")
            ))),
        }
    };
    let xyz = triple(["x", "y", "z"], true)?.unwrap_or([0, 1, 2]);
    let normal = triple(["nx", "ny", "nz"], false)?;
    let viewpoint = triple(["vx", "vy", "vz"], false)?;
    let mut checked = vec![false; v.properties.len()];
    for i in xyz
        .iter()
        .chain(normal.iter().flatten())
        .chain(viewpoint.iter().flatten())
    {
        checked[*i] = true;
    }
    Ok(Layout {
        xyz,
        normal,
        viewpoint,
        checked,
    })
}

/// The parsed vertex arrays.
struct Vertices {
    points: Vec<Point3<f64>>,
    normals: Option<Vec<Vector3<f64>>>,
    viewpoints: Option<Vec<Point3<f64>>>,
}

impl Vertices {
    fn with_capacity(n: usize, layout: &Layout) -> Self {
        Self {
            points: Vec::with_capacity(n),
            normals: layout.normal.map(|_| Vec::with_capacity(n)),
            viewpoints: layout.viewpoint.map(|_| Vec::with_capacity(n)),
        }
    }

    fn push(&mut self, layout: &Layout, v: &[f64]) {
        let [x, y, z] = layout.xyz;
        self.points.push(Point3::new(v[x], v[y], v[z]));
        if let (Some(n), Some([a, b, c])) = (self.normals.as_mut(), layout.normal) {
            n.push(Vector3::new(v[a], v[b], v[c]));
        }
        if let (Some(p), Some([a, b, c])) = (self.viewpoints.as_mut(), layout.viewpoint) {
            p.push(Point3::new(v[a], v[b], v[c]));
        }
    }
}

pub(crate) fn read_ply_named(data: &[u8], file: &str) -> Result<PointCloud, FormatError> {
    let _span = tracing::info_span!("read_ply", file, bytes = data.len()).entered();
    let header = parse_header(file, data)?;
    let Some(vertex_index) = header.elements.iter().position(|e| e.name == "vertex") else {
        return Err(FormatError::Text {
            file: file.to_string(),
            line: header.lines,
            problem: "no vertex element".into(),
        });
    };
    let layout = vertex_layout(file, &header.elements[vertex_index])?;
    let body = &data[header.body_start..];
    let vertices = match header.encoding {
        Encoding::BinaryBe => {
            return Err(FormatError::Unsupported {
                file: file.to_string(),
                problem: "binary_big_endian PLY (convert to binary_little_endian or ascii)".into(),
            })
        }
        Encoding::BinaryLe => read_binary_body(file, data, &header, vertex_index, &layout)?,
        Encoding::Ascii => {
            read_ascii_body(file, utf8(file, body)?, &header, vertex_index, &layout)?
        }
    };
    let Vertices {
        points,
        normals,
        viewpoints,
    } = vertices;
    let viewpoints = viewpoints.unwrap_or_else(|| points.clone());
    tracing::debug!(
        points = points.len(),
        normals = normals.is_some(),
        "read PLY"
    );
    PointCloud::new(points, viewpoints, normals).map_err(|source| FormatError::Cloud {
        file: file.to_string(),
        source,
    })
}

fn read_binary_body(
    file: &str,
    data: &[u8],
    header: &Header,
    vertex_index: usize,
    layout: &Layout,
) -> Result<Vertices, FormatError> {
    let mut c = Cursor::new(file, data);
    c.take(header.body_start, "header")?;
    let skip_list =
        |c: &mut Cursor<'_>, count: Scalar, item: Scalar, name: &str| -> Result<(), FormatError> {
            let at = c.pos();
            let n = count.read(c, name)?;
            if n < 0.0 {
                return Err(c.error_at(at, format!("list '{name}' has negative length {n}")));
            }
            // n ≤ 2³² here, so the product fits in u64 / usize on 64-bit targets; checked anyway.
            let bytes = (n as usize)
                .checked_mul(item.size())
                .ok_or_else(|| c.error_at(at, "list too long"))?;
            c.take(bytes, name)?;
            Ok(())
        };
    let skip_elements = |c: &mut Cursor<'_>, elements: &[Element]| -> Result<(), FormatError> {
        for element in elements {
            if element.properties.is_empty() {
                continue;
            }
            check_fits(c, element)?;
            for _ in 0..element.count {
                for p in &element.properties {
                    match p.kind {
                        Kind::Scalar(s) => {
                            c.take(s.size(), &p.name)?;
                        }
                        Kind::List { count, item } => skip_list(c, count, item, &p.name)?,
                    }
                }
            }
        }
        Ok(())
    };
    skip_elements(&mut c, &header.elements[..vertex_index])?;
    let vertex = &header.elements[vertex_index];
    let n = check_fits(&c, vertex)?;
    let mut out = Vertices::with_capacity(n, layout);
    let mut values = vec![0.0; vertex.properties.len()];
    for k in 0..n {
        for (i, p) in vertex.properties.iter().enumerate() {
            match p.kind {
                Kind::Scalar(s) => {
                    let at = c.pos();
                    let v = s.read(&mut c, &p.name)?;
                    if layout.checked[i] && !v.is_finite() {
                        return Err(
                            c.error_at(at, format!("vertex {k}: {} is not finite ({v})", p.name))
                        );
                    }
                    values[i] = v;
                }
                Kind::List { count, item } => skip_list(&mut c, count, item, &p.name)?,
            }
        }
        out.push(layout, &values);
    }
    // Faces and edges after the vertices are not used, but a file cut short inside them is
    // damaged all the same: they are read through, not trusted by their count.
    skip_elements(&mut c, &header.elements[vertex_index + 1..])?;
    Ok(out)
}

/// The element's count, checked against the bytes left (binary).
fn check_fits(c: &Cursor<'_>, element: &Element) -> Result<usize, FormatError> {
    let min = element.min_binary_bytes().max(1);
    let fits = c.remaining() / min;
    match usize::try_from(element.count) {
        Ok(n) if n <= fits => Ok(n),
        _ => Err(c.error_at(
            c.pos(),
            format!(
                "header declares {} '{}' elements of at least {min} bytes, but only {} bytes follow",
                element.count,
                element.name,
                c.remaining()
            ),
        )),
    }
}

/// Whitespace-separated tokens of the ASCII body with their line numbers.
struct Tokens<'a> {
    lines: std::str::Split<'a, char>,
    current: std::str::SplitAsciiWhitespace<'a>,
    line: usize,
    file: &'a str,
}

impl<'a> Tokens<'a> {
    fn next(&mut self, what: &str) -> Result<(&'a str, usize), FormatError> {
        loop {
            if let Some(t) = self.current.next() {
                return Ok((t, self.line));
            }
            let Some(l) = self.lines.next() else {
                return Err(FormatError::Text {
                    file: self.file.to_string(),
                    line: self.line,
                    problem: format!("truncated: expected {what}"),
                });
            };
            self.line += 1;
            self.current = l.split_ascii_whitespace();
        }
    }

    fn number(&mut self, what: &str) -> Result<(f64, usize), FormatError> {
        let (t, line) = self.next(what)?;
        let v = t.parse::<f64>().map_err(|_| FormatError::Text {
            file: self.file.to_string(),
            line,
            problem: format!("{what} '{}' is not a number", clip(t)),
        })?;
        Ok((v, line))
    }

    /// Reads through every row of `elements` (each value at least one token, so a count
    /// beyond the data ends at its last line as "truncated").
    fn skip_elements(&mut self, elements: &[Element]) -> Result<(), FormatError> {
        for element in elements {
            if element.properties.is_empty() {
                continue;
            }
            for _ in 0..element.count {
                for p in &element.properties {
                    match p.kind {
                        Kind::Scalar(_) => {
                            self.next(&p.name)?;
                        }
                        Kind::List { .. } => self.skip_list(&p.name)?,
                    }
                }
            }
        }
        Ok(())
    }

    fn skip_list(&mut self, name: &str) -> Result<(), FormatError> {
        let (t, line) = self.next(name)?;
        let n = t.parse::<u64>().map_err(|_| FormatError::Text {
            file: self.file.to_string(),
            line,
            problem: format!("list '{name}' length '{}' is not a count", clip(t)),
        })?;
        // Each item needs a token; running out ends the loop with an error.
        for _ in 0..n {
            self.next(name)?;
        }
        Ok(())
    }
}

fn read_ascii_body(
    file: &str,
    body: &str,
    header: &Header,
    vertex_index: usize,
    layout: &Layout,
) -> Result<Vertices, FormatError> {
    let mut tokens = Tokens {
        lines: body.split('\n'),
        current: "".split_ascii_whitespace(),
        line: header.lines,
        file,
    };
    tokens.skip_elements(&header.elements[..vertex_index])?;
    let vertex = &header.elements[vertex_index];
    // Every value takes at least one character and a separator.
    let fits = (body.len() + 1) / (2 * vertex.properties.len().max(1));
    let n = match usize::try_from(vertex.count) {
        Ok(n) if n <= fits => n,
        _ => {
            return Err(FormatError::Text {
                file: file.to_string(),
                line: vertex.line,
                problem: format!(
                    "header declares {} vertices but the {} bytes of data hold at most {fits}",
                    vertex.count,
                    body.len()
                ),
            })
        }
    };
    let mut out = Vertices::with_capacity(n, layout);
    let mut values = vec![0.0; vertex.properties.len()];
    for k in 0..n {
        for (i, p) in vertex.properties.iter().enumerate() {
            match p.kind {
                Kind::Scalar(_) => {
                    let (v, line) = tokens.number(&p.name)?;
                    if layout.checked[i] && !v.is_finite() {
                        return Err(FormatError::Text {
                            file: file.to_string(),
                            line,
                            problem: format!("vertex {k}: {} is not finite ({v})", p.name),
                        });
                    }
                    values[i] = v;
                }
                Kind::List { .. } => tokens.skip_list(&p.name)?,
            }
        }
        out.push(layout, &values);
    }
    // As in binary files: the elements after the vertices must be there in full.
    tokens.skip_elements(&header.elements[vertex_index + 1..])?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(normals: bool, viewpoints: bool) -> PointCloud {
        let points: Vec<Point3<f64>> = (0..7)
            .map(|i| {
                let t = f64::from(i);
                Point3::new(t / 3.0, -1e-7 * t, 1e20 + t)
            })
            .collect();
        let vps = if viewpoints {
            points
                .iter()
                .map(|p| Point3::new(p.x + 1.0, 0.1, -2.0))
                .collect()
        } else {
            points.clone()
        };
        let n = normals.then(|| {
            (0..7)
                .map(|i| Vector3::new(0.0, f64::from(i).sin(), 1.0).normalize())
                .collect()
        });
        PointCloud::new(points, vps, n).expect("valid")
    }

    #[test]
    fn a_vertex_label_is_written_after_the_geometry_and_skipped_on_reading() {
        let c = cloud(true, true);
        let values: Vec<u32> = (0..7).map(|i| i / 3 + 40).collect();
        let comments = vec!["map_index 0 = m_a".to_string(), "bad\nline".to_string()];
        for enc in [PlyEncoding::Ascii, PlyEncoding::BinaryLittleEndian] {
            let label = VertexLabel {
                name: "map_index",
                values: &values,
                comments: &comments,
            };
            let bytes = write_ply_bytes_labelled(&c, enc, Some(label));
            let text = String::from_utf8_lossy(&bytes);
            assert!(text.contains("comment map_index 0 = m_a\ncomment bad line\n"));
            assert!(text.contains("property double vz\nproperty uint map_index\nend_header"));
            assert_eq!(read_ply_bytes(&bytes).expect("reads"), c, "{enc:?}");
            let plain = write_ply_bytes(&c, enc);
            if enc == PlyEncoding::BinaryLittleEndian {
                // Each vertex: 9 doubles, then the label.
                let body = &bytes[bytes.len() - 7 * (9 * 8 + 4)..];
                assert_eq!(body[9 * 8..9 * 8 + 4], 40u32.to_le_bytes());
                assert_eq!(body[body.len() - 4..], 42u32.to_le_bytes());
            } else {
                assert!(text.trim_end().ends_with(" 42"), "{text}");
            }
            // A label of the wrong length is left out.
            let short = VertexLabel {
                values: &values[..3],
                ..label
            };
            assert_eq!(write_ply_bytes_labelled(&c, enc, Some(short)), plain);
        }
    }

    #[test]
    fn round_trips_both_encodings_with_and_without_extras() {
        for enc in [PlyEncoding::Ascii, PlyEncoding::BinaryLittleEndian] {
            for normals in [false, true] {
                for viewpoints in [false, true] {
                    let c = cloud(normals, viewpoints);
                    let bytes = write_ply_bytes(&c, enc);
                    assert_eq!(
                        read_ply_bytes(&bytes).expect("reads"),
                        c,
                        "{enc:?} {normals} {viewpoints}"
                    );
                }
            }
        }
    }

    #[test]
    fn reads_foreign_layouts() {
        // Float properties in odd order, colours, a face element after the vertices, CRLF.
        let text = "ply\r\nformat ascii 1.0\r\ncomment made by hand\r\nelement vertex 2\r\n\
            property uchar red\r\nproperty float z\r\nproperty float y\r\nproperty list uchar int junk\r\n\
            property float x\r\nelement face 1\r\nproperty list uchar int vertex_indices\r\nend_header\r\n\
            255 3 2 2 7 7 1\r\n0 6 5 0 4\r\n3 0 1 1\r\n";
        let c = read_ply_bytes(text.as_bytes()).expect("reads");
        assert_eq!(
            c.points(),
            [Point3::new(1.0, 2.0, 3.0), Point3::new(4.0, 5.0, 6.0)]
        );
        assert_eq!(c.viewpoints(), c.points());
        assert!(c.normals().is_none());

        // Binary: an element before the vertices, float32 coordinates, a list in the vertex.
        let mut data = b"ply\nformat binary_little_endian 1.0\nelement camera 2\nproperty uchar id\n\
            property list uchar float junk\nelement vertex 1\nproperty float x\nproperty short tag\n\
            property list ushort uchar bytes\nproperty float y\nproperty float z\nend_header\n"
            .to_vec();
        data.extend([1, 1]);
        data.extend(0.5f32.to_le_bytes());
        data.extend([2, 0]);
        data.extend(1.5f32.to_le_bytes());
        data.extend((-7i16).to_le_bytes());
        data.extend(3u16.to_le_bytes());
        data.extend([9, 9, 9]);
        data.extend(2.5f32.to_le_bytes());
        data.extend(3.5f32.to_le_bytes());
        let c = read_ply_bytes(&data).expect("reads");
        assert_eq!(c.points(), [Point3::new(1.5, 2.5, 3.5)]);
    }

    /// A face element declared after the vertices and cut short is a damaged file, in both
    /// encodings, though the faces themselves are not used.
    #[test]
    fn a_file_truncated_inside_its_faces_is_refused() {
        let head = |format: &str, faces: u64| {
            format!(
                "ply\nformat {format} 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
                 property float z\nelement face {faces}\nproperty list uchar int vertex_indices\n\
                 end_header\n"
            )
        };
        let vertices = "0 0 0\n1 0 0\n0 1 0\n";
        let whole = format!("{}{vertices}3 0 1 2\n", head("ascii", 1));
        assert_eq!(read_ply_bytes(whole.as_bytes()).expect("whole").len(), 3);
        let cut = format!("{}{vertices}3 0 1 2\n3 0", head("ascii", 1_000_000_000));
        let err = read_ply_bytes(cut.as_bytes()).expect_err("truncated ascii faces");
        assert!(err.to_string().contains("truncated"), "{err}");

        let binary = |faces: u64, rows: usize| {
            let mut data = head("binary_little_endian", faces).into_bytes();
            for v in [[0f32, 0., 0.], [1., 0., 0.], [0., 1., 0.]] {
                v.iter().for_each(|x| data.extend(x.to_le_bytes()));
            }
            for _ in 0..rows {
                data.extend_from_slice(&[3]);
                [0i32, 1, 2]
                    .iter()
                    .for_each(|i| data.extend(i.to_le_bytes()));
            }
            data
        };
        assert_eq!(read_ply_bytes(&binary(2, 2)).expect("whole").len(), 3);
        let err = read_ply_bytes(&binary(1_000_000_000, 2)).expect_err("huge face count");
        assert!(err.to_string().contains("face"), "{err}");
        let mut short = binary(2, 2);
        short.truncate(short.len() - 3);
        let err = read_ply_bytes(&short).expect_err("cut inside a face");
        assert!(err.to_string().contains("vertex_indices"), "{err}");
    }

    #[test]
    fn refuses_bad_files_with_locations() {
        let head = "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nend_header\n";
        let err = read_ply_bytes(format!("{head}1 2 3\n4 nan 6\n").as_bytes()).expect_err("nan");
        assert!(matches!(err, FormatError::Text { line: 9, .. }), "{err}");
        let err = read_ply_bytes(format!("{head}1 2 3\n4 5\n   \n").as_bytes()).expect_err("short");
        assert!(err.to_string().contains("truncated"), "{err}");
        let err = read_ply_bytes(format!("{head}1 2 3\n4 x 6\n").as_bytes()).expect_err("junk");
        assert!(err.to_string().contains("not a number"), "{err}");

        let be = head.replace("ascii", "binary_big_endian");
        let err = read_ply_bytes(be.as_bytes()).expect_err("big endian");
        assert!(matches!(err, FormatError::Unsupported { .. }), "{err}");

        let no_z = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n";
        let err = read_ply_bytes(no_z.as_bytes()).expect_err("no z");
        assert!(err.to_string().contains("x, y, z"), "{err}");
        let partial_normals = head.replace("end_header", "property float nx\nend_header");
        assert!(read_ply_bytes(partial_normals.as_bytes()).is_err());
        let empty = head.replace("vertex 2", "vertex 0");
        let err = read_ply_bytes(empty.as_bytes()).expect_err("empty");
        assert!(matches!(err, FormatError::Cloud { .. }), "{err}");
        assert!(read_ply_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\n").is_err());
        assert!(read_ply_bytes(b"PLY\n").is_err());

        let huge = head.replace("vertex 2", "vertex 1152921504606846976");
        let err = read_ply_bytes(format!("{huge}1 2 3\n").as_bytes()).expect_err("huge");
        assert!(err.to_string().contains("at most"), "{err}");
        let huge_bin = huge.replace("ascii", "binary_little_endian");
        let err = read_ply_bytes(huge_bin.as_bytes()).expect_err("huge");
        assert!(matches!(err, FormatError::Binary { .. }), "{err}");

        let mut bin = head.replace("ascii", "binary_little_endian").into_bytes();
        bin.extend(
            [1.0f64, 2.0, 3.0, 4.0, f64::INFINITY, 6.0]
                .iter()
                .flat_map(|v| v.to_le_bytes()),
        );
        let at = bin.len() - 16;
        let err = read_ply_bytes(&bin).expect_err("inf");
        assert!(
            matches!(err, FormatError::Binary { offset, .. } if offset == at as u64),
            "{err}"
        );
    }
}
