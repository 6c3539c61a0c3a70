//! A [`Trajectory`] in the formats a lab's tools load directly, each read back by
//! [`Trajectory::load`] (which picks the reader by the file extension).
//!
//! Every format carries the same content: node times `t`, inputs `u`, states `x`, the 2 ms
//! re-simulation (`resim_*`; CSV: re-derived when read), the plant parameters, the problem
//! and the solver statistics. Floats are written so that they read back bit-identical (binary
//! `f64` in NPZ and MAT, shortest round-trip decimal in CSV and JSON).
//!
//! - [`Format::Json`]: the trajectory file of [`super::trajectory`].
//! - [`Format::Csv`]: one row per node `k = 0..N`, header `t,u,theta,alpha,theta_dot,alpha_dot`
//!   after `#` comment lines; `u[k]` is held over `[t[k], t[k+1])` and the last row's `u` is 0
//!   (the sequence is over, as replay applies it). The last comment line, `# meta: {...}`, is
//!   the JSON object of [`Trajectory::summary`] without the derived sizes: parameters,
//!   problem, solver statistics. MATLAB: `M = readmatrix('f.csv', 'CommentStyle', '#')`
//!   (columns as in the header), or `T = readtable('f.csv', 'CommentStyle', '#')`.
//! - [`Format::Npz`]: NumPy's uncompressed archive (`numpy.load`): `t` (N+1), `u` (N),
//!   `x` (N+1, 4), `resim_t`, `resim_u`, `resim_x`, every number of the meta object as its
//!   own array under its dotted path (`params.mp`, `problem.horizon`, `kkt.stationarity`,
//!   `cost`, ...), and `meta_json` (UTF-8 bytes of the meta object:
//!   `json.loads(z["meta_json"].tobytes())`).
//! - [`Format::Mat`]: a MATLAB MAT-file (level 5 / v7 layout, uncompressed; `load('f.mat')`)
//!   written by the `matrw` crate: column vectors `t`, `u`, `resim_t`, `resim_u`, matrices
//!   `x` (N+1 x 4), `resim_x`, `u_ts = [t(1:N) u]` (what a Simulink *From Workspace* block
//!   takes), structs `params`, `problem`, `solver` (status, iterations, cost, KKT, ...) and
//!   the char array `meta_json`.
//!
//! Readers take the arrays from the file and the scalars from the meta object, then run the
//! checks of [`Trajectory::load`] ([`Trajectory::validated`]).

use super::trajectory::{Trajectory, TrajectoryError};
use qube_plant::files::{read_bytes, read_text, write_file, Limit, JSON_LIMIT};
use serde_json::{Map, Value};
use std::io::Cursor;
use std::path::{Path, PathBuf};

/// A file format of a trajectory export.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Format {
    /// The trajectory file of [`super::trajectory`].
    Json,
    /// Header row and one row per node, metadata in a `# meta:` line.
    Csv,
    /// NumPy's uncompressed `.npz` archive.
    Npz,
    /// A MATLAB MAT-file (level 5).
    Mat,
}

/// Binary exports: a 60 s plan on the finest grid is a few MB.
const BINARY_LIMIT: Limit = Limit {
    what: "trajectory file",
    bytes: 512 << 20,
};

/// The CSV header row.
pub const CSV_HEADER: &str = "t,u,theta,alpha,theta_dot,alpha_dot";

impl Format {
    /// Every format, in the order of the CLI's help.
    pub const ALL: [Format; 4] = [Format::Json, Format::Csv, Format::Npz, Format::Mat];

    /// The name on the command line and the file extension.
    pub fn name(self) -> &'static str {
        match self {
            Format::Json => "json",
            Format::Csv => "csv",
            Format::Npz => "npz",
            Format::Mat => "mat",
        }
    }

    /// The format named `name` (`json`, `csv`, `npz`, `mat`, case-insensitive).
    pub fn from_name(name: &str) -> Option<Format> {
        Self::ALL
            .into_iter()
            .find(|f| f.name().eq_ignore_ascii_case(name))
    }

    /// The format of `path` by its extension; `None` for any other extension.
    pub fn from_path(path: &Path) -> Option<Format> {
        path.extension()
            .and_then(|e| e.to_str())
            .and_then(Self::from_name)
    }
}

fn parse_err(file: &Path, message: impl Into<String>) -> TrajectoryError {
    TrajectoryError::Parse {
        file: file.to_path_buf(),
        message: message.into(),
    }
}

/// The trajectory minus its arrays (and minus the summary's derived `intervals`,
/// `horizon_s`): the parameters, the problem, the solver statistics and the resim's `dt` and
/// maxima.
pub fn meta(tr: &Trajectory) -> Value {
    let mut v = tr.summary();
    if let Some(o) = v.as_object_mut() {
        o.remove("intervals");
        o.remove("horizon_s");
    }
    v
}

/// The re-simulation's `t`, `u`, `x` as read from a file.
type ResimArrays = (Vec<f64>, Vec<f64>, Vec<[f64; 4]>);

/// The trajectory of `meta` with the arrays put back (`resim` arrays empty: re-derived).
fn from_parts(
    mut meta: Value,
    t: Vec<f64>,
    u: Vec<f64>,
    x: Vec<[f64; 4]>,
    resim: Option<ResimArrays>,
    file: &Path,
) -> Result<Trajectory, TrajectoryError> {
    let o = meta
        .as_object_mut()
        .ok_or_else(|| parse_err(file, "meta: not a JSON object"))?;
    o.insert("t".into(), serde_json::json!(t));
    o.insert("u".into(), serde_json::json!(u));
    o.insert("x".into(), serde_json::json!(x));
    match resim {
        Some((rt, ru, rx)) => {
            let r = o
                .get_mut("resim")
                .and_then(Value::as_object_mut)
                .ok_or_else(|| parse_err(file, "meta: key `resim` missing"))?;
            r.insert("t".into(), serde_json::json!(rt));
            r.insert("u".into(), serde_json::json!(ru));
            r.insert("x".into(), serde_json::json!(rx));
        }
        // Re-derived from u by `validated`.
        None => {
            o.remove("resim");
        }
    }
    let tr: Trajectory = serde_path_to_error::deserialize(meta).map_err(|e| {
        parse_err(
            file,
            match e.path().to_string().as_str() {
                "." | "" => format!("meta: {}", e.into_inner()),
                key => format!("meta: key `{key}`: {}", e.into_inner()),
            },
        )
    })?;
    tr.validated(file)
}

/// Write `tr` to `path` in `format`.
pub fn save(tr: &Trajectory, path: &Path, format: Format) -> Result<(), TrajectoryError> {
    let bytes = match format {
        Format::Json => serde_json::to_vec(tr).expect("Trajectory always serialises"),
        Format::Csv => to_csv(tr).into_bytes(),
        Format::Npz => to_npz(tr),
        Format::Mat => to_mat(tr),
    };
    Ok(write_file(path, bytes)?)
}

/// Read a trajectory in `format` from `path`.
pub fn load(path: &Path, format: Format) -> Result<Trajectory, TrajectoryError> {
    match format {
        Format::Json => Trajectory::from_json(&read_text(path, JSON_LIMIT)?, path),
        Format::Csv => from_csv(&read_text(path, JSON_LIMIT)?, path),
        Format::Npz => from_npz(&read_bytes(path, BINARY_LIMIT)?, path),
        Format::Mat => from_mat(&read_bytes(path, BINARY_LIMIT)?, path),
    }
}

// ---------------------------------------------------------------------------------------
// CSV

/// The CSV text of `tr` (see the module docs).
pub fn to_csv(tr: &Trajectory) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(64 * tr.x.len() + 4096);
    s.push_str(
        "# qube fhocp trajectory: one row per node k = 0..N, SI units (s, V, rad, rad/s); u[k] is held over [t[k], t[k+1]), the last row's u is 0 (the sequence is over)\n",
    );
    s.push_str(
        "# MATLAB: M = readmatrix(file, 'CommentStyle', '#'); t = M(:,1); u = M(:,2); x = M(:,3:6); Simulink From Workspace: [t u]\n",
    );
    let _ = writeln!(s, "# meta: {}", meta(tr));
    s.push_str(CSV_HEADER);
    s.push('\n');
    for (k, (t, x)) in tr.t.iter().zip(&tr.x).enumerate() {
        let u = tr.u.get(k).copied().unwrap_or(0.0);
        let _ = writeln!(s, "{t:?},{u:?},{:?},{:?},{:?},{:?}", x[0], x[1], x[2], x[3]);
    }
    s
}

/// Read the CSV export (`file` names the source in errors).
pub fn from_csv(text: &str, file: &Path) -> Result<Trajectory, TrajectoryError> {
    let mut meta = None;
    let mut header = false;
    let (mut t, mut u, mut x) = (Vec::new(), Vec::new(), Vec::new());
    for (i, line) in text.lines().enumerate() {
        let line = line.trim_end_matches('\r');
        let at = |m: String| parse_err(file, format!("line {}: {m}", i + 1));
        if let Some(c) = line.strip_prefix('#') {
            if let Some(m) = c.trim_start().strip_prefix("meta:") {
                meta = Some(
                    serde_json::from_str::<Value>(m.trim())
                        .map_err(|e| at(format!("meta: {e}")))?,
                );
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        if !header {
            if line.trim() != CSV_HEADER {
                return Err(at(format!(
                    "expected the header row `{CSV_HEADER}`, found `{}`",
                    qube_plant::files::one_line(line)
                )));
            }
            header = true;
            continue;
        }
        let v: Vec<f64> = line
            .split(',')
            .map(|f| f.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| at(format!("{e}")))?;
        if v.len() != 6 {
            return Err(at(format!("{} columns, expected 6", v.len())));
        }
        t.push(v[0]);
        u.push(v[1]);
        x.push([v[2], v[3], v[4], v[5]]);
    }
    let meta = meta.ok_or_else(|| parse_err(file, "no `# meta: {...}` line"))?;
    if !header {
        return Err(parse_err(file, format!("no header row `{CSV_HEADER}`")));
    }
    // The last row's u is the 0 after the sequence.
    u.pop();
    from_parts(meta, t, u, x, None, file)
}

// ---------------------------------------------------------------------------------------
// NPZ

/// Every number (and array of numbers) of `v` under its dotted path.
fn leaves(prefix: &str, v: &Value, out: &mut Vec<(String, Vec<f64>)>) {
    let key = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    match v {
        Value::Object(o) => {
            for (k, v) in o {
                leaves(&key(k), v, out);
            }
        }
        Value::Number(n) => out.push((prefix.to_string(), vec![n.as_f64().unwrap_or(f64::NAN)])),
        Value::Bool(b) => out.push((prefix.to_string(), vec![f64::from(u8::from(*b))])),
        Value::Array(a) if a.iter().all(Value::is_number) => out.push((
            prefix.to_string(),
            a.iter().filter_map(Value::as_f64).collect(),
        )),
        _ => {}
    }
}

fn states(x: &[[f64; 4]]) -> ndarray::Array2<f64> {
    ndarray::Array2::from_shape_fn((x.len(), 4), |(i, j)| x[i][j])
}

fn to_npz(tr: &Trajectory) -> Vec<u8> {
    let mut w = ndarray_npy::NpzWriter::new(Cursor::new(Vec::new()));
    add_npz_arrays(&mut w, tr).expect("writing an NPZ archive to memory cannot fail");
    w.finish()
        .expect("writing an NPZ archive to memory cannot fail")
        .into_inner()
}

fn add_npz_arrays(
    w: &mut ndarray_npy::NpzWriter<Cursor<Vec<u8>>>,
    tr: &Trajectory,
) -> Result<(), ndarray_npy::WriteNpzError> {
    use ndarray::{arr0, Array1};
    let r = &tr.resim;
    let m = meta(tr);
    w.add_array("t", &Array1::from(tr.t.clone()))?;
    w.add_array("u", &Array1::from(tr.u.clone()))?;
    w.add_array("x", &states(&tr.x))?;
    w.add_array("resim_t", &Array1::from(r.t.clone()))?;
    w.add_array("resim_u", &Array1::from(r.u.clone()))?;
    w.add_array("resim_x", &states(&r.x))?;
    let mut l = Vec::new();
    leaves("", &m, &mut l);
    for (k, v) in l {
        if v.len() == 1 {
            w.add_array(k, &arr0(v[0]))?;
        } else {
            w.add_array(k, &Array1::from(v))?;
        }
    }
    w.add_array("meta_json", &Array1::from(m.to_string().into_bytes()))
}

fn from_npz(bytes: &[u8], file: &Path) -> Result<Trajectory, TrajectoryError> {
    use ndarray::{Array1, Array2};
    let bad = |m: String| parse_err(file, m);
    let mut z = ndarray_npy::NpzReader::new(Cursor::new(bytes))
        .map_err(|e| bad(format!("not an NPZ archive: {e}")))?;
    let v1 = |z: &mut ndarray_npy::NpzReader<_>, k: &str| -> Result<Vec<f64>, TrajectoryError> {
        let a: Array1<f64> = z.by_name(k).map_err(|e| bad(format!("array `{k}`: {e}")))?;
        Ok(a.to_vec())
    };
    let v2 =
        |z: &mut ndarray_npy::NpzReader<_>, k: &str| -> Result<Vec<[f64; 4]>, TrajectoryError> {
            let a: Array2<f64> = z.by_name(k).map_err(|e| bad(format!("array `{k}`: {e}")))?;
            if a.ncols() != 4 {
                return Err(bad(format!(
                    "array `{k}`: {} columns, expected 4",
                    a.ncols()
                )));
            }
            Ok(a.rows()
                .into_iter()
                .map(|r| [r[0], r[1], r[2], r[3]])
                .collect())
        };
    let meta: Array1<u8> = z
        .by_name("meta_json")
        .map_err(|e| bad(format!("array `meta_json`: {e}")))?;
    let meta: Value = serde_json::from_slice(meta.as_slice().unwrap_or(&meta.to_vec()))
        .map_err(|e| bad(format!("array `meta_json`: {e}")))?;
    let (t, u, x) = (v1(&mut z, "t")?, v1(&mut z, "u")?, v2(&mut z, "x")?);
    let resim = (
        v1(&mut z, "resim_t")?,
        v1(&mut z, "resim_u")?,
        v2(&mut z, "resim_x")?,
    );
    from_parts(meta, t, u, x, Some(resim), file)
}

// ---------------------------------------------------------------------------------------
// MAT

/// A MATLAB value of a JSON value: numbers and booleans as doubles, number arrays as row
/// vectors, strings as char arrays, objects as structs, `null` as `[]`.
fn mat_of(v: &Value) -> matrw::MatVariable {
    use matrw::MatVariable;
    match v {
        Value::Number(n) => MatVariable::from(n.as_f64().unwrap_or(f64::NAN)),
        Value::Bool(b) => MatVariable::from(f64::from(u8::from(*b))),
        Value::String(s) => MatVariable::from(s.as_str()),
        Value::Array(a) if a.iter().all(Value::is_number) => {
            MatVariable::from(a.iter().filter_map(Value::as_f64).collect::<Vec<f64>>())
        }
        Value::Object(o) => MatVariable::Structure(matrw::Structure::new(
            o.iter().map(|(k, v)| (k.clone(), mat_of(v))).collect(),
        )),
        // Arrays of other values do not occur in the meta object; null is [].
        _ => MatVariable::from(Vec::<f64>::new()),
    }
}

/// A column-major `rows x cols` double matrix.
fn matrix(rows: usize, cols: usize, colmajor: Vec<f64>) -> matrw::MatVariable {
    matrw::MatVariable::NumericArray(
        matrw::NumericArray::new(vec![rows, cols], matrw::MatlabType::F64(colmajor), None)
            .expect("dimensions match the data"),
    )
}

fn column(v: &[f64]) -> matrw::MatVariable {
    matrix(v.len(), 1, v.to_vec())
}

fn states_colmajor(x: &[[f64; 4]]) -> matrw::MatVariable {
    let data = (0..4).flat_map(|j| x.iter().map(move |r| r[j])).collect();
    matrix(x.len(), 4, data)
}

fn to_mat(tr: &Trajectory) -> Vec<u8> {
    let m = meta(tr);
    let mut f = matrw::MatFile::new();
    let r = &tr.resim;
    f.insert("t", column(&tr.t));
    f.insert("u", column(&tr.u));
    f.insert("x", states_colmajor(&tr.x));
    let n = tr.u.len();
    let u_ts = tr.t[..n].iter().chain(&tr.u).copied().collect();
    f.insert("u_ts", matrix(n, 2, u_ts));
    f.insert("resim_t", column(&r.t));
    f.insert("resim_u", column(&r.u));
    f.insert("resim_x", states_colmajor(&r.x));
    let mut solver = Map::new();
    if let Value::Object(o) = &m {
        for (k, v) in o {
            match k.as_str() {
                "params" | "problem" => f.insert(k, mat_of(v)),
                "resim" => {}
                _ => {
                    solver.insert(k.clone(), v.clone());
                }
            }
        }
    }
    if let Some(rv) = m.get("resim") {
        solver.insert("resim".into(), rv.clone());
    }
    f.insert("solver", mat_of(&Value::Object(solver)));
    f.insert(
        "meta_json",
        matrw::MatVariable::from(m.to_string().as_str()),
    );
    mat_bytes(f)
}

/// The bytes of a MAT-file. `matrw` writes to a path and does not report write errors, so
/// the file goes to a private temporary path and is read back whole.
fn mat_bytes(f: matrw::MatFile) -> Vec<u8> {
    static SEQ: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let tmp: PathBuf = std::env::temp_dir().join(format!(
        "qube-export-{}-{}.mat",
        std::process::id(),
        SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    let path = tmp.to_string_lossy().into_owned();
    let res = matrw::save_matfile_v7(&path, f, false);
    let bytes = std::fs::read(&tmp);
    let _ = std::fs::remove_file(&tmp);
    match (res, bytes) {
        (Ok(()), Ok(b)) => b,
        (Err(e), _) => panic!("writing a MAT-file to {path} failed: {e}"),
        (_, Err(e)) => panic!("reading back the MAT-file {path} failed: {e}"),
    }
}

fn from_mat(bytes: &[u8], file: &Path) -> Result<Trajectory, TrajectoryError> {
    let bad = |m: String| parse_err(file, m);
    // matrw's parse errors span lines with a drawn backtrace: their first line says enough.
    let f = matrw::load_matfile_from_u8(bytes).map_err(|e| {
        let e = e.to_string();
        bad(format!(
            "not a MAT-file (level 5) or damaged: {}",
            e.lines().next().unwrap_or("").trim()
        ))
    })?;
    let get = |k: &str| {
        f.iter()
            .find(|(name, _)| name.as_str() == k)
            .map(|(_, v)| v)
            .ok_or_else(|| bad(format!("no variable `{k}`")))
    };
    let vec = |k: &str| -> Result<Vec<f64>, TrajectoryError> {
        get(k)?
            .to_vec_f64()
            .ok_or_else(|| bad(format!("variable `{k}`: not a double array")))
    };
    let mat4 = |k: &str| -> Result<Vec<[f64; 4]>, TrajectoryError> {
        let v = get(k)?;
        let dim = v.dim();
        let data = v
            .to_vec_f64()
            .ok_or_else(|| bad(format!("variable `{k}`: not a double array")))?;
        if dim.len() != 2 || dim[1] != 4 || dim[0] * 4 != data.len() {
            return Err(bad(format!(
                "variable `{k}`: size {dim:?}, expected [n, 4]"
            )));
        }
        let n = dim[0];
        Ok((0..n)
            .map(|i| [data[i], data[n + i], data[2 * n + i], data[3 * n + i]])
            .collect())
    };
    let meta: String = get("meta_json")?
        .to_vec_char()
        .ok_or_else(|| bad("variable `meta_json`: not a char array".into()))?
        .into_iter()
        .collect();
    let meta: Value =
        serde_json::from_str(&meta).map_err(|e| bad(format!("variable `meta_json`: {e}")))?;
    let resim = (vec("resim_t")?, vec("resim_u")?, mat4("resim_x")?);
    from_parts(meta, vec("t")?, vec("u")?, mat4("x")?, Some(resim), file)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fhocp::{solve_default, Init, Problem};
    use crate::nlp::SqpSettings;
    use qube_plant::Params;

    fn short() -> Trajectory {
        let p = Problem {
            horizon: 1.0,
            intervals: 25,
            substeps: 4,
            ..Problem::default()
        };
        solve_default(
            &p,
            &Params::default(),
            &Init::Zero,
            SqpSettings::default(),
            |_| {},
        )
        .unwrap()
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn every_format_reads_back_bit_identical() {
        let tr = short();
        let dir = std::env::temp_dir().join(format!("qube_export_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for f in Format::ALL {
            let path = dir.join(format!("traj.{}", f.name()));
            save(&tr, &path, f).unwrap();
            assert_eq!(Format::from_path(&path), Some(f));
            let back = Trajectory::load(&path).unwrap();
            assert_eq!(bits(&back.u), bits(&tr.u), "{f:?}");
            assert_eq!(bits(&back.t), bits(&tr.t), "{f:?}");
            let flat = |x: &[[f64; 4]]| bits(&x.iter().flatten().copied().collect::<Vec<_>>());
            assert_eq!(flat(&back.x), flat(&tr.x), "{f:?}");
            assert_eq!(back.cost.to_bits(), tr.cost.to_bits(), "{f:?}");
            assert_eq!(back.resim, tr.resim, "{f:?}");
            assert_eq!(back, tr, "{f:?}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn npz_and_mat_carry_the_parameters_by_name() {
        let tr = short();
        let mut l = Vec::new();
        leaves("", &meta(&tr), &mut l);
        let get = |k: &str| l.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone());
        assert_eq!(get("params.mp"), Some(vec![tr.params.mp]));
        assert_eq!(get("problem.horizon"), Some(vec![1.0]));
        assert_eq!(get("problem.x0"), Some(vec![0.0; 4]));
        assert_eq!(get("iterations"), Some(vec![tr.iterations as f64]));
        let f = matrw::load_matfile_from_u8(&to_mat(&tr)).unwrap();
        assert_eq!(f["params"]["mp"].to_f64(), Some(tr.params.mp));
        assert_eq!(f["solver"]["cost"].to_f64(), Some(tr.cost));
        assert_eq!(f["u_ts"].dim(), vec![25, 2]);
        let u_ts = f["u_ts"].to_vec_f64().unwrap();
        assert_eq!(&u_ts[25..], &tr.u[..]);
        assert_eq!(&u_ts[..25], &tr.t[..25]);
    }

    #[test]
    fn damaged_exports_are_one_error_naming_the_file() {
        let tr = short();
        let f = Path::new("x.csv");
        let csv = to_csv(&tr);
        let e = from_csv(&csv.replace(CSV_HEADER, "t,u"), f)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("x.csv: ") && e.contains("header"), "{e}");
        let e = from_csv(&csv.replacen("\n0.04,", "\n0.04x,", 1), f)
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.csv") && e.contains("line"), "{e}");
        let e = from_npz(b"not a zip", Path::new("x.npz"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.npz") && e.contains("NPZ"), "{e}");
        let e = from_mat(&[0u8; 200], Path::new("x.mat"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.mat"), "{e}");
        assert_eq!(e.lines().count(), 1, "{e}");
    }
}
