//! Map files as ROS map_server writes them: a PGM image plus a YAML sidecar.
//!
//! YAML subset (enough for map_server files): one `key: value` per line, `#` comments, scalars (optionally
//! quoted) and flow lists `[a, b, c]`. Nested blocks are rejected with a clear error rather than misread.
//!
//! Interpretation (ROS "trinary" mode): a pixel value `v` (scaled to 0..255 by `maxval`) gives
//! `p = (255 - v) / 255` (or `v / 255` with `negate: 1`); `p > occupied_thresh` is occupied,
//! `p < free_thresh` is free, anything between is unknown. The writer emits 0 (occupied), 254 (free) and
//! 205 (unknown), as map_saver does.

use crate::error::MapError;
use crate::grid::{Cell, Grid};
use std::path::{Path, PathBuf};

/// Pixel values written for each cell state (map_saver's convention).
pub const PGM_OCCUPIED: u8 = 0;
pub const PGM_FREE: u8 = 254;
pub const PGM_UNKNOWN: u8 = 205;

/// A decoded PGM image; samples are scaled to 0..=255.
#[derive(Debug, Clone, PartialEq)]
pub struct PgmImage {
    pub width: usize,
    pub height: usize,
    /// Row-major, top row first (image order).
    pub pixels: Vec<u8>,
}

/// The YAML sidecar's content.
#[derive(Debug, Clone, PartialEq)]
pub struct MapMeta {
    /// Image path as written in the YAML (relative to the YAML file's directory unless absolute).
    pub image: String,
    pub resolution_m: f64,
    /// (x, y, yaw) of the lower-left pixel's corner in the world.
    pub origin: [f64; 3],
    pub occupied_thresh: f64,
    pub free_thresh: f64,
    pub negate: bool,
}

impl MapMeta {
    /// ROS map_saver's thresholds.
    pub fn new(image: impl Into<String>, resolution_m: f64, origin: [f64; 3]) -> Self {
        Self {
            image: image.into(),
            resolution_m,
            origin,
            occupied_thresh: 0.65,
            free_thresh: 0.196,
            negate: false,
        }
    }
}

fn pgm_err(file: &str, reason: impl Into<String>) -> MapError {
    MapError::Pgm {
        file: file.to_string(),
        reason: reason.into(),
    }
}

/// Reads header tokens, skipping whitespace and `#` comments (which run to the end of the line).
struct HeaderReader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> HeaderReader<'a> {
    fn skip_space_and_comments(&mut self) {
        while self.pos < self.data.len() {
            let b = self.data[self.pos];
            if b == b'#' {
                while self.pos < self.data.len() && self.data[self.pos] != b'\n' {
                    self.pos += 1;
                }
            } else if b.is_ascii_whitespace() {
                self.pos += 1;
            } else {
                break;
            }
        }
    }

    fn token(&mut self) -> Option<&'a [u8]> {
        self.skip_space_and_comments();
        let start = self.pos;
        while self.pos < self.data.len()
            && !self.data[self.pos].is_ascii_whitespace()
            && self.data[self.pos] != b'#'
        {
            self.pos += 1;
        }
        (self.pos > start).then(|| &self.data[start..self.pos])
    }

    fn number(&mut self, file: &str, field: &str, max: u64) -> Result<u64, MapError> {
        let tok = self
            .token()
            .ok_or_else(|| pgm_err(file, format!("header ends before the {field}")))?;
        let text = String::from_utf8_lossy(tok);
        let value: u64 = text
            .parse()
            .map_err(|_| pgm_err(file, format!("{field} `{text}` is not a positive integer")))?;
        if value == 0 || value > max {
            return Err(pgm_err(
                file,
                format!("{field} {value} is out of range 1..={max}"),
            ));
        }
        Ok(value)
    }
}

/// Largest image side accepted; guards against absurd allocations from a corrupt header.
const MAX_SIDE: u64 = 1 << 15;

/// Parses a P5 (binary) or P2 (ASCII) PGM. `file` only labels errors.
pub fn parse_pgm(data: &[u8], file: &str) -> Result<PgmImage, MapError> {
    let mut r = HeaderReader { data, pos: 0 };
    let magic = r
        .token()
        .ok_or_else(|| pgm_err(file, "empty file (expected magic P5 or P2)"))?;
    let binary = match magic {
        b"P5" => true,
        b"P2" => false,
        other => {
            let shown: String = String::from_utf8_lossy(&other[..other.len().min(8)]).into();
            return Err(pgm_err(
                file,
                format!("bad magic `{shown}` (expected P5 or P2; P1/P3/P4/P6 are not grey maps)"),
            ));
        }
    };
    let header = PgmHeader {
        width: r.number(file, "width", MAX_SIDE)? as usize,
        height: r.number(file, "height", MAX_SIDE)? as usize,
        maxval: r.number(file, "maxval", 65535)?,
    };
    let pixels = if binary {
        binary_raster(&mut r, &header, file)?
    } else {
        ascii_raster(&mut r, &header, file)?
    };
    Ok(PgmImage {
        width: header.width,
        height: header.height,
        pixels,
    })
}

/// The PGM header's size and sample range.
struct PgmHeader {
    width: usize,
    height: usize,
    maxval: u64,
}

impl PgmHeader {
    fn samples(&self) -> usize {
        self.width * self.height
    }

    /// Sample `v` at pixel `i`, checked against maxval and scaled to 0..=255.
    fn scaled(&self, v: u64, i: usize, file: &str) -> Result<u8, MapError> {
        let maxval = self.maxval;
        if v > maxval {
            return Err(pgm_err(
                file,
                format!("sample {v} at pixel {i} exceeds maxval {maxval}"),
            ));
        }
        Ok(((v * 255 + maxval / 2) / maxval) as u8)
    }
}

/// The P5 raster: one or two bytes per sample (big-endian), exactly the header's size.
fn binary_raster(
    r: &mut HeaderReader<'_>,
    header: &PgmHeader,
    file: &str,
) -> Result<Vec<u8>, MapError> {
    let (width, height, n) = (header.width, header.height, header.samples());
    // Exactly one whitespace byte separates maxval from the raster (a comment is not allowed there).
    match r.data.get(r.pos) {
        Some(b) if b.is_ascii_whitespace() => r.pos += 1,
        Some(_) => return Err(pgm_err(file, "no whitespace between maxval and raster")),
        None => {
            return Err(pgm_err(
                file,
                format!("truncated: header ends, raster of {n} samples missing"),
            ));
        }
    }
    let bytes_per = if header.maxval > 255 { 2 } else { 1 };
    let raster = &r.data[r.pos..];
    let need = n * bytes_per;
    if raster.len() < need {
        return Err(pgm_err(
            file,
            format!(
                "truncated raster: {width} x {height} needs {need} bytes, found {}",
                raster.len()
            ),
        ));
    }
    if raster.len() > need {
        return Err(pgm_err(
            file,
            format!(
                "size mismatch: {width} x {height} needs {need} raster bytes, found {} ({} extra)",
                raster.len(),
                raster.len() - need
            ),
        ));
    }
    let mut pixels = Vec::with_capacity(n);
    for i in 0..n {
        let v = if bytes_per == 2 {
            u64::from(raster[2 * i]) << 8 | u64::from(raster[2 * i + 1])
        } else {
            u64::from(raster[i])
        };
        pixels.push(header.scaled(v, i, file)?);
    }
    Ok(pixels)
}

/// The P2 raster: whitespace-separated decimal samples, exactly the header's count.
fn ascii_raster(
    r: &mut HeaderReader<'_>,
    header: &PgmHeader,
    file: &str,
) -> Result<Vec<u8>, MapError> {
    let (width, height, n) = (header.width, header.height, header.samples());
    let mut pixels = Vec::with_capacity(n);
    for i in 0..n {
        let tok = r.token().ok_or_else(|| {
            pgm_err(
                file,
                format!("truncated: {width} x {height} needs {n} samples, found {i}"),
            )
        })?;
        let text = String::from_utf8_lossy(tok);
        let v: u64 = text
            .parse()
            .map_err(|_| pgm_err(file, format!("sample {i} `{text}` is not a number")))?;
        pixels.push(header.scaled(v, i, file)?);
    }
    if r.token().is_some() {
        return Err(pgm_err(
            file,
            format!("size mismatch: more than {n} samples for {width} x {height}"),
        ));
    }
    Ok(pixels)
}

/// Encodes a P5 (binary) PGM with maxval 255.
pub fn encode_pgm_p5(img: &PgmImage, comment: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(img.pixels.len() + 64);
    out.extend_from_slice(b"P5\n");
    for line in comment.lines() {
        out.extend_from_slice(format!("# {line}\n").as_bytes());
    }
    out.extend_from_slice(format!("{} {}\n255\n", img.width, img.height).as_bytes());
    out.extend_from_slice(&img.pixels);
    out
}

/// Encodes a P2 (ASCII) PGM with maxval 255 (handy for diffs and hand-edited test maps).
pub fn encode_pgm_p2(img: &PgmImage) -> Vec<u8> {
    let mut s = format!("P2\n{} {}\n255\n", img.width, img.height);
    for row in img.pixels.chunks(img.width.max(1)) {
        let line: Vec<String> = row.iter().map(|v| v.to_string()).collect();
        s.push_str(&line.join(" "));
        s.push('\n');
    }
    s.into_bytes()
}

/// One parsed YAML value of the supported subset.
#[derive(Debug, Clone, PartialEq)]
enum YamlValue {
    Scalar(String),
    List(Vec<String>),
}

fn unquote(s: &str) -> String {
    let s = s.trim();
    if s.len() >= 2
        && ((s.starts_with('"') && s.ends_with('"')) || (s.starts_with('\'') && s.ends_with('\'')))
    {
        s[1..s.len() - 1].to_string()
    } else {
        s.to_string()
    }
}

/// Removes a trailing comment: `#` at the start or after whitespace, outside quotes.
fn strip_comment(line: &str) -> &str {
    let mut quote: Option<char> = None;
    let mut prev_space = true;
    for (i, ch) in line.char_indices() {
        match quote {
            Some(q) if ch == q => quote = None,
            Some(_) => {}
            None if ch == '"' || ch == '\'' => quote = Some(ch),
            None if ch == '#' && prev_space => return &line[..i],
            None => {}
        }
        prev_space = ch.is_whitespace();
    }
    line
}

/// Parses the YAML subset into ordered (key, value, line) entries.
fn parse_yaml_subset(text: &str, file: &str) -> Result<Vec<(String, YamlValue, usize)>, MapError> {
    let mut out: Vec<(String, YamlValue, usize)> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let yerr = |reason: String| MapError::Yaml {
            file: file.to_string(),
            line: line_no,
            reason,
        };
        let line = strip_comment(raw).trim_end();
        if line.trim().is_empty() || line.trim() == "---" {
            continue;
        }
        if line.starts_with([' ', '\t']) {
            return Err(yerr(
                "indented line: nested YAML blocks are not supported in map files".into(),
            ));
        }
        let Some((key, value)) = line.split_once(':') else {
            return Err(yerr(format!(
                "expected `key: value`, found `{}`",
                line.trim()
            )));
        };
        let key = unquote(key);
        if key.is_empty() {
            return Err(yerr("empty key".into()));
        }
        let value = value.trim();
        let parsed = if let Some(inner) = value.strip_prefix('[') {
            let inner = inner
                .strip_suffix(']')
                .ok_or_else(|| yerr(format!("flow list for `{key}` is not closed with `]`")))?;
            if inner.contains(['[', ']', '{', '}']) {
                return Err(yerr(format!("nested list for `{key}` is not supported")));
            }
            let items: Vec<String> = if inner.trim().is_empty() {
                Vec::new()
            } else {
                inner.split(',').map(unquote).collect()
            };
            YamlValue::List(items)
        } else if value.is_empty() {
            return Err(yerr(format!(
                "key `{key}` has no value (block values are not supported)"
            )));
        } else {
            YamlValue::Scalar(unquote(value))
        };
        if out.iter().any(|(k, _, _)| *k == key) {
            return Err(yerr(format!("duplicate key `{key}`")));
        }
        out.push((key, parsed, line_no));
    }
    Ok(out)
}

/// Parses a map_server YAML sidecar. Unknown keys are ignored (map_server ignores them too), except that
/// `mode` must be `trinary` if present because only that interpretation is implemented.
pub fn parse_map_yaml(text: &str, file: &str) -> Result<MapMeta, MapError> {
    let keys = MapKeys {
        entries: parse_yaml_subset(text, file)?,
        file,
    };
    let image = keys
        .scalar("image")?
        .ok_or_else(|| keys.missing("image"))?
        .to_string();
    if image.is_empty() {
        return Err(keys.bad("image", "empty path".into()));
    }
    let resolution_m = keys
        .number("resolution")?
        .ok_or_else(|| keys.missing("resolution"))?;
    if resolution_m <= 0.0 {
        return Err(keys.bad("resolution", format!("{resolution_m} must be > 0")));
    }
    let origin = keys.origin()?;
    let (occupied_thresh, free_thresh) = keys.thresholds()?;
    let negate = match keys.scalar("negate")? {
        None => false,
        Some("0") | Some("false") | Some("False") => false,
        Some("1") | Some("true") | Some("True") => true,
        Some(other) => {
            return Err(keys.bad("negate", format!("`{other}` is not 0/1/true/false")));
        }
    };
    if let Some(mode) = keys.scalar("mode")?
        && mode != "trinary"
    {
        return Err(keys.bad(
            "mode",
            format!("`{mode}` is not supported (only `trinary`)"),
        ));
    }
    Ok(MapMeta {
        image,
        resolution_m,
        origin,
        occupied_thresh,
        free_thresh,
        negate,
    })
}

/// The sidecar's parsed keys, read by type with errors naming the file and key.
struct MapKeys<'a> {
    entries: Vec<(String, YamlValue, usize)>,
    file: &'a str,
}

impl MapKeys<'_> {
    fn get(&self, key: &'static str) -> Option<&YamlValue> {
        self.entries
            .iter()
            .find(|(k, _, _)| k == key)
            .map(|(_, v, _)| v)
    }

    fn bad(&self, key: &str, reason: String) -> MapError {
        MapError::BadValue {
            file: self.file.to_string(),
            key: key.to_string(),
            reason,
        }
    }

    fn missing(&self, key: &'static str) -> MapError {
        MapError::MissingKey {
            file: self.file.to_string(),
            key,
        }
    }

    fn scalar(&self, key: &'static str) -> Result<Option<&str>, MapError> {
        match self.get(key) {
            None => Ok(None),
            Some(YamlValue::Scalar(s)) => Ok(Some(s.as_str())),
            Some(YamlValue::List(_)) => {
                Err(self.bad(key, "expected a scalar, found a list".into()))
            }
        }
    }

    fn number(&self, key: &'static str) -> Result<Option<f64>, MapError> {
        match self.scalar(key)? {
            None => Ok(None),
            Some(s) => match s.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(Some(v)),
                _ => Err(self.bad(key, format!("`{s}` is not a finite number"))),
            },
        }
    }

    /// `origin: [x, y, yaw]`, three finite numbers.
    fn origin(&self) -> Result<[f64; 3], MapError> {
        match self.get("origin") {
            None => Err(self.missing("origin")),
            Some(YamlValue::Scalar(s)) => {
                Err(self.bad("origin", format!("expected [x, y, yaw], found `{s}`")))
            }
            Some(YamlValue::List(items)) => {
                if items.len() != 3 {
                    return Err(self.bad(
                        "origin",
                        format!("expected 3 numbers [x, y, yaw], found {}", items.len()),
                    ));
                }
                let mut o = [0.0; 3];
                for (slot, item) in o.iter_mut().zip(items) {
                    *slot = item
                        .parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite())
                        .ok_or_else(|| {
                            self.bad("origin", format!("`{item}` is not a finite number"))
                        })?;
                }
                Ok(o)
            }
        }
    }

    /// (occupied_thresh, free_thresh), map_server's defaults when absent, in [0, 1] and ordered.
    fn thresholds(&self) -> Result<(f64, f64), MapError> {
        let occupied_thresh = self.number("occupied_thresh")?.unwrap_or(0.65);
        let free_thresh = self.number("free_thresh")?.unwrap_or(0.196);
        if !(0.0..=1.0).contains(&occupied_thresh) || !(0.0..=1.0).contains(&free_thresh) {
            return Err(self.bad(
                "occupied_thresh",
                format!(
                    "thresholds must lie in [0, 1] (occupied {occupied_thresh}, free {free_thresh})"
                ),
            ));
        }
        if free_thresh > occupied_thresh {
            return Err(self.bad(
                "free_thresh",
                format!("{free_thresh} is above occupied_thresh {occupied_thresh}"),
            ));
        }
        Ok((occupied_thresh, free_thresh))
    }
}

/// Serialises the sidecar in map_saver's layout.
pub fn encode_map_yaml(meta: &MapMeta) -> String {
    format!(
        "image: {}\nresolution: {:.6}\norigin: [{:.6}, {:.6}, {:.6}]\nnegate: {}\noccupied_thresh: {}\nfree_thresh: {}\n",
        meta.image,
        meta.resolution_m,
        meta.origin[0],
        meta.origin[1],
        meta.origin[2],
        u8::from(meta.negate),
        meta.occupied_thresh,
        meta.free_thresh
    )
}

/// Builds a grid from an image and its metadata (trinary interpretation).
pub fn grid_from_image(img: &PgmImage, meta: &MapMeta) -> Result<Grid, MapError> {
    let mut cells = vec![Cell::Unknown; img.width * img.height];
    for row in 0..img.height {
        // Image row 0 is the top of the map, grid row 0 is the bottom.
        let iy = img.height - 1 - row;
        for ix in 0..img.width {
            let v = f64::from(img.pixels[row * img.width + ix]);
            let p = if meta.negate {
                v / 255.0
            } else {
                (255.0 - v) / 255.0
            };
            cells[iy * img.width + ix] = if p > meta.occupied_thresh {
                Cell::Occupied
            } else if p < meta.free_thresh {
                Cell::Free
            } else {
                Cell::Unknown
            };
        }
    }
    Grid::from_cells(img.width, img.height, meta.resolution_m, meta.origin, cells)
}

/// The image map_saver would write for a grid.
pub fn image_from_grid(grid: &Grid) -> PgmImage {
    let (w, h) = (grid.width(), grid.height());
    let mut pixels = vec![0u8; w * h];
    for iy in 0..h {
        let row = h - 1 - iy;
        for ix in 0..w {
            pixels[row * w + ix] = match grid.cells()[iy * w + ix] {
                Cell::Free => PGM_FREE,
                Cell::Occupied => PGM_OCCUPIED,
                Cell::Unknown => PGM_UNKNOWN,
            };
        }
    }
    PgmImage {
        width: w,
        height: h,
        pixels,
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>, MapError> {
    std::fs::read(path).map_err(|e| MapError::Io {
        file: path.display().to_string(),
        message: format!("cannot read: {e}"),
    })
}

fn write_file(path: &Path, data: &[u8]) -> Result<(), MapError> {
    std::fs::write(path, data).map_err(|e| MapError::Io {
        file: path.display().to_string(),
        message: format!("cannot write: {e}"),
    })
}

/// Resolves the image path relative to the YAML file's directory, as map_server does.
pub fn image_path(yaml_path: &Path, meta: &MapMeta) -> PathBuf {
    let p = Path::new(&meta.image);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        yaml_path.parent().unwrap_or_else(|| Path::new(".")).join(p)
    }
}

/// Loads a map from its YAML sidecar (which names the image).
pub fn load_map(yaml_path: &Path) -> Result<Grid, MapError> {
    let yaml_name = yaml_path.display().to_string();
    let bytes = read_file(yaml_path)?;
    let text = String::from_utf8(bytes).map_err(|_| MapError::Yaml {
        file: yaml_name.clone(),
        line: 0,
        reason: "not valid UTF-8".into(),
    })?;
    let meta = parse_map_yaml(&text, &yaml_name)?;
    let img_path = image_path(yaml_path, &meta);
    let img = parse_pgm(&read_file(&img_path)?, &img_path.display().to_string())?;
    grid_from_image(&img, &meta)
}

/// Writes `<dir>/<stem>.pgm` (P5) and `<dir>/<stem>.yaml`; returns the YAML path.
pub fn save_map(grid: &Grid, dir: &Path, stem: &str) -> Result<PathBuf, MapError> {
    let (pgm, yaml) = encode_map(grid, stem);
    let yaml_path = dir.join(format!("{stem}.yaml"));
    write_file(&dir.join(format!("{stem}.pgm")), &pgm)?;
    write_file(&yaml_path, yaml.as_bytes())?;
    Ok(yaml_path)
}

/// The bytes `save_map` writes: (PGM, YAML).
pub fn encode_map(grid: &Grid, stem: &str) -> (Vec<u8>, String) {
    let meta = MapMeta::new(format!("{stem}.pgm"), grid.resolution_m(), grid.origin());
    let pgm = encode_pgm_p5(
        &image_from_grid(grid),
        "occupancy grid written by the planner crate",
    );
    (pgm, encode_map_yaml(&meta))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_grid() -> Grid {
        let mut g = Grid::new(7, 5, 0.05, [-1.0, 2.0, 0.0], Cell::Free).unwrap();
        g.set(0, 0, Cell::Occupied);
        g.set(6, 4, Cell::Unknown);
        g.set(3, 2, Cell::Occupied);
        g
    }

    #[test]
    fn p5_and_yaml_roundtrip_through_files() {
        let dir = std::env::temp_dir().join(format!("planner-mapio-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let g = sample_grid();
        let yaml = save_map(&g, &dir, "m").unwrap();
        let back = load_map(&yaml).unwrap();
        assert_eq!(back, g);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn p2_with_comments_and_other_maxval_parses() {
        // maxval 15: 0 -> 0 (occupied), 15 -> 255 (free), 12 -> 204 (unknown band).
        let text = b"P2\n# a comment\n3 # inline comment\n2\n15\n0 15 12\n15 15 0\n";
        let img = parse_pgm(text, "t.pgm").unwrap();
        assert_eq!((img.width, img.height), (3, 2));
        assert_eq!(img.pixels, vec![0, 255, 204, 255, 255, 0]);
        let meta = MapMeta::new("t.pgm", 0.1, [0.0; 3]);
        let g = grid_from_image(&img, &meta).unwrap();
        // Top image row is the grid's top row (iy = 1).
        assert_eq!(g.get(0, 1), Some(Cell::Occupied));
        assert_eq!(g.get(1, 1), Some(Cell::Free));
        assert_eq!(g.get(2, 1), Some(Cell::Unknown));
        assert_eq!(g.get(2, 0), Some(Cell::Occupied));
    }

    #[test]
    fn p2_encoding_roundtrips() {
        let img = image_from_grid(&sample_grid());
        assert_eq!(parse_pgm(&encode_pgm_p2(&img), "x").unwrap(), img);
    }

    #[test]
    fn sixteen_bit_p5_scales_samples() {
        let mut data = b"P5 2 1 65535\n".to_vec();
        data.extend_from_slice(&[0xff, 0xff, 0x00, 0x00]);
        let img = parse_pgm(&data, "x").unwrap();
        assert_eq!(img.pixels, vec![255, 0]);
    }

    #[test]
    fn negate_flips_interpretation() {
        let img = PgmImage {
            width: 2,
            height: 1,
            pixels: vec![0, 255],
        };
        let mut meta = MapMeta::new("x", 0.1, [0.0; 3]);
        meta.negate = true;
        let g = grid_from_image(&img, &meta).unwrap();
        assert_eq!(g.get(0, 0), Some(Cell::Free));
        assert_eq!(g.get(1, 0), Some(Cell::Occupied));
    }

    fn pgm_reason(data: &[u8]) -> String {
        match parse_pgm(data, "bad.pgm") {
            Err(MapError::Pgm { file, reason }) => {
                assert_eq!(file, "bad.pgm");
                reason
            }
            other => panic!("expected a PGM error, got {other:?}"),
        }
    }

    #[test]
    fn corrupt_pgm_files_give_named_errors() {
        assert!(pgm_reason(b"").contains("empty"));
        assert!(pgm_reason(b"P6\n2 2\n255\n").contains("bad magic"));
        assert!(pgm_reason(b"\x89PNG\r\n").contains("bad magic"));
        assert!(pgm_reason(b"P5\n2 x\n255\n").contains("height"));
        assert!(pgm_reason(b"P5\n2 2\n0\n").contains("maxval"));
        assert!(pgm_reason(b"P5\n2 2\n").contains("maxval"));
        assert!(pgm_reason(b"P5\n2 2\n255\n\x00\x00\x00").contains("truncated"));
        assert!(pgm_reason(b"P5\n2 2\n255").contains("truncated"));
        assert!(pgm_reason(b"P5\n2 1\n255\n\x00\x00\x00").contains("size mismatch"));
        assert!(pgm_reason(b"P5\n1 1\n100\n\xc8").contains("exceeds maxval"));
        assert!(pgm_reason(b"P2\n2 2\n255\n1 2 3").contains("truncated"));
        assert!(pgm_reason(b"P2\n2 1\n255\n1 2 3").contains("size mismatch"));
        assert!(pgm_reason(b"P2\n2 1\n255\n1 zz").contains("not a number"));
        assert!(pgm_reason(b"P5\n99999999 2\n255\n").contains("out of range"));
    }

    #[test]
    fn yaml_subset_parses_map_server_file() {
        let text = "# saved by map_saver\nimage: \"lab.pgm\"  # the image\nresolution: 0.050000\n\
                    origin: [-1.5, 2, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n";
        let m = parse_map_yaml(text, "lab.yaml").unwrap();
        assert_eq!(m.image, "lab.pgm");
        assert_eq!(m.resolution_m, 0.05);
        assert_eq!(m.origin, [-1.5, 2.0, 0.0]);
        assert!(!m.negate);
        assert_eq!(parse_map_yaml(&encode_map_yaml(&m), "x").unwrap(), m);
    }

    #[test]
    fn yaml_errors_name_file_line_and_key() {
        let e = parse_map_yaml("image: a.pgm\norigin: [0, 0, 0]\n", "m.yaml").unwrap_err();
        assert_eq!(
            e,
            MapError::MissingKey {
                file: "m.yaml".into(),
                key: "resolution"
            }
        );
        assert!(e.to_string().contains("m.yaml") && e.to_string().contains("resolution"));

        let e = parse_map_yaml("image: a.pgm\nresolution: 0.05\norigin: [0, 0]\n", "m.yaml")
            .unwrap_err();
        assert!(
            matches!(e, MapError::BadValue { ref key, .. } if key == "origin"),
            "{e}"
        );
        let e = parse_map_yaml("image: a.pgm\nresolution: abc\norigin: [0,0,0]\n", "m.yaml")
            .unwrap_err();
        assert!(matches!(e, MapError::BadValue { ref key, .. } if key == "resolution"));
        let e = parse_map_yaml("image: a.pgm\norigin:\n  - 0\n", "m.yaml").unwrap_err();
        assert!(matches!(e, MapError::Yaml { line: 2, .. }), "{e}");
        let e = parse_map_yaml("image a.pgm\n", "m.yaml").unwrap_err();
        assert!(matches!(e, MapError::Yaml { line: 1, .. }));
        let e = parse_map_yaml("image: a\nimage: b\n", "m.yaml").unwrap_err();
        assert!(e.to_string().contains("duplicate"));
        let e =
            parse_map_yaml("image: a\nresolution: 1\norigin: [0, 0, 0\n", "m.yaml").unwrap_err();
        assert!(e.to_string().contains("not closed"));
        let e = parse_map_yaml(
            "image: a\nresolution: 1\norigin: [0,0,0]\nmode: scale\n",
            "m.yaml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("mode"));
    }

    #[test]
    fn load_map_reports_missing_image_and_dimension_problems() {
        let dir = std::env::temp_dir().join(format!("planner-mapio-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let yaml = dir.join("m.yaml");
        std::fs::write(
            &yaml,
            "image: nothere.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n",
        )
        .unwrap();
        let e = load_map(&yaml).unwrap_err();
        assert!(
            matches!(e, MapError::Io { ref file, .. } if file.ends_with("nothere.pgm")),
            "{e}"
        );

        std::fs::write(dir.join("t.pgm"), b"P5\n4 4\n255\n\x00\x00").unwrap();
        std::fs::write(&yaml, "image: t.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n").unwrap();
        let e = load_map(&yaml).unwrap_err();
        assert!(
            e.to_string().contains("t.pgm") && e.to_string().contains("truncated"),
            "{e}"
        );
        assert!(load_map(&dir.join("absent.yaml")).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn fuzzed_headers_never_panic() {
        // Deterministic byte mutations of a valid file: every outcome must be Ok or Err, never a panic.
        let base = encode_pgm_p5(&image_from_grid(&sample_grid()), "c");
        let mut state = 0x1234_5678_u64;
        for _ in 0..2000 {
            let mut data = base.clone();
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let pos = (state >> 33) as usize % data.len();
            data[pos] = (state >> 17) as u8;
            let cut = (state >> 40) as usize % (data.len() + 1);
            data.truncate(cut.max(pos));
            let _ = parse_pgm(&data, "fuzz.pgm");
        }
    }
}
