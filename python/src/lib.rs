//! `qube._qube`: the native module of the `qube` Python package (PyO3, abi3).
//!
//! A thin binding: every result comes from the library functions the CLI calls (the same
//! FHOCP solve, scenario run, campaign and log reader), converted to numpy arrays and dicts.
//! Errors are raised as subclasses of `qube.QubeError` by kind (`ConfigError`, `FileError`,
//! `SolverError`, `RunError`, by the binding's `Error`) with the one-line message the CLI prints after
//! `error: `. Long calls (solves, runs, campaigns) release the GIL; a Python controller takes
//! it back for its callback only (`PyController`).

#![warn(missing_docs)]
use numpy::{Complex64, PyArray1, PyArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyAttributeError, PyException, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use qube_campaign::{self as qcampaign, Campaign, CampaignError, RunOutcome};
use qube_mpc::design::Designs;
use qube_mpc::design::DesignsError;
use qube_mpc::spec::DesignSpec;
use qube_ocp::fhocp::{self as ocp, FhocpError, Init, Problem, Trajectory, TrajectoryError};
use qube_ocp::nlp::{SqpError, SqpSettings, SqpStatus};
use qube_plant::files::SettingsError;
use qube_plant::log::{self as qlog, Column, LogError};
use qube_plant::lti::{Equilibrium, LinearModel, NumericError, Output, C64};
use qube_plant::{Model, Params, State};
use qube_runtime::control::{ControlInput as RtInput, Controller, Outcome};
use qube_runtime::runner::{run_engine_on, RunOptions, RunResult};
use qube_runtime::scenario::{ScenarioError, ScenarioFile};
use qube_runtime::supervisor::Controllers;
use qube_runtime::telemetry::Telemetry;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};

create_exception!(
    qube,
    QubeError,
    PyException,
    "A qube error: bad input (the message names the file, the key and the problem) or a failed run. \
     Every error qube raises is one of its subclasses: ConfigError, FileError, SolverError, RunError."
);
create_exception!(
    qube,
    ConfigError,
    QubeError,
    "A file, key or setting is wrong: bad TOML, an unknown key, a value out of range or inconsistent, \
     a controller stack that cannot be built from it. The message names the file and the key."
);
create_exception!(
    qube,
    FileError,
    QubeError,
    "A file cannot be read or written: missing, not a regular file, too large, not an MCAP log."
);
create_exception!(
    qube,
    SolverError,
    QubeError,
    "A design or solve failed on valid settings: no stabilising Riccati solution, a pole \
     placement or minimum-time search that cannot be done, bounded numerics that gave up. \
     (An FHOCP that does not converge is a status of its Trajectory, not an error.)"
);
create_exception!(
    qube,
    RunError,
    QubeError,
    "A run failed once started: the device, the real-time placement, the live server, or a \
     campaign's run or threads."
);

/// A Rust error as it comes.
type Source = Box<dyn std::error::Error + Send + Sync>;

/// Why a call failed, by kind: each kind is raised as its subclass of `qube.QubeError`, with
/// the one-line message the CLI prints after `error: `.
#[derive(Debug, thiserror::Error)]
enum Error {
    /// `qube.ConfigError`.
    #[error(transparent)]
    Config(Source),
    /// `qube.FileError`.
    #[error(transparent)]
    File(Source),
    /// `qube.SolverError`.
    #[error(transparent)]
    Solver(Source),
    /// `qube.RunError`.
    #[error(transparent)]
    Run(Source),
}

impl From<Error> for PyErr {
    fn from(e: Error) -> PyErr {
        let s = e.to_string();
        let m = s.lines().next().unwrap_or("unknown error").to_string();
        match e {
            Error::Config(_) => ConfigError::new_err(m),
            Error::File(_) => FileError::new_err(m),
            Error::Solver(_) => SolverError::new_err(m),
            Error::Run(_) => RunError::new_err(m),
        }
    }
}

impl From<SettingsError> for Error {
    fn from(e: SettingsError) -> Self {
        match e {
            SettingsError::Read(_) | SettingsError::Write(_) => Error::File(e.into()),
            _ => Error::Config(e.into()),
        }
    }
}

impl From<TrajectoryError> for Error {
    fn from(e: TrajectoryError) -> Self {
        match e {
            TrajectoryError::Read(_) | TrajectoryError::Write(_) => Error::File(e.into()),
            _ => Error::Config(e.into()),
        }
    }
}

impl From<ScenarioError> for Error {
    fn from(e: ScenarioError) -> Self {
        match e {
            ScenarioError::Io { .. } | ScenarioError::Read(_) => Error::File(e.into()),
            ScenarioError::Build { .. }
            | ScenarioError::Check { .. }
            | ScenarioError::Invalid { .. } => Error::Config(e.into()),
        }
    }
}

impl From<CampaignError> for Error {
    fn from(e: CampaignError) -> Self {
        match e {
            CampaignError::Scenario(s) => s.into(),
            CampaignError::Io { .. } | CampaignError::Read(_) => Error::File(e.into()),
            CampaignError::Check { .. } | CampaignError::Invalid { .. } => Error::Config(e.into()),
        }
    }
}

impl From<FhocpError> for Error {
    fn from(e: FhocpError) -> Self {
        match e {
            FhocpError::MinTime(_) => Error::Solver(e.into()),
            FhocpError::Sqp(_) | FhocpError::Guess(_) => Error::Config(e.into()),
        }
    }
}

impl From<SqpError> for Error {
    fn from(e: SqpError) -> Self {
        Error::Config(e.into())
    }
}

impl From<DesignsError> for Error {
    fn from(e: DesignsError) -> Self {
        Error::Solver(e.into())
    }
}

impl From<NumericError> for Error {
    fn from(e: NumericError) -> Self {
        Error::Solver(e.into())
    }
}

impl From<LogError> for Error {
    fn from(e: LogError) -> Self {
        Error::File(e.into())
    }
}

impl Error {
    /// A failure of a run that started (the scenario and its stack were built): a file it
    /// writes is a [`Error::File`], anything else a [`Error::Run`].
    fn of_run(e: ScenarioError) -> Self {
        match e {
            ScenarioError::Io { .. } | ScenarioError::Read(_) => Error::File(e.into()),
            _ => Error::Run(e.into()),
        }
    }

    /// A failure of a campaign's runs (its file was loaded): as [`Error::of_run`].
    fn of_campaign_run(e: CampaignError) -> Self {
        match e {
            CampaignError::Scenario(s) => Error::of_run(s),
            CampaignError::Io { .. } | CampaignError::Read(_) => Error::File(e.into()),
            CampaignError::Check { .. } | CampaignError::Invalid { .. } => Error::Run(e.into()),
        }
    }
}

/// A message as a bad-input error of its own (a key of a `Params` edit or a problem dict,
/// the `runs`/`threads` of a campaign call).
fn config(message: String) -> PyErr {
    Error::Config(message.into()).into()
}

/// The CLI's one-line message of an error that is none of the kinds above (JSON conversion
/// of a result): the base `qube.QubeError`.
fn err(e: impl std::fmt::Display) -> PyErr {
    let s = e.to_string();
    QubeError::new_err(s.lines().next().unwrap_or("unknown error").to_string())
}

/// A JSON value as the Python object `json.loads` makes of it.
fn json_py(py: Python<'_>, v: &impl serde::Serialize) -> PyResult<PyObject> {
    let text = serde_json::to_string(v).map_err(err)?;
    Ok(py.import("json")?.call_method1("loads", (text,))?.unbind())
}

fn arr1(py: Python<'_>, v: &[f64]) -> PyObject {
    PyArray1::from_slice(py, v).into_any().unbind()
}

/// Rows of 4 as an (n, 4) array.
fn arr_n4(py: Python<'_>, rows: impl ExactSizeIterator<Item = [f64; 4]>) -> PyResult<PyObject> {
    let n = rows.len();
    let flat: Vec<f64> = rows.flat_map(|r| r.into_iter()).collect();
    Ok(PyArray1::from_vec(py, flat)
        .reshape([n, 4])?
        .into_any()
        .unbind())
}

fn carr(py: Python<'_>, v: &[C64]) -> PyObject {
    let c: Vec<Complex64> = v.iter().map(|z| Complex64::new(z.re, z.im)).collect();
    PyArray1::from_vec(py, c).into_any().unbind()
}

// ---------------------------------------------------------------------------------------
// Params, linearisation, designs
// ---------------------------------------------------------------------------------------

/// The plant's physical parameters (SI units, names of the report's Table 1).
///
/// `Params()` is the default set (`qube params`); `Params(Km=0.05)` overrides keys;
/// `Params.load(path)` reads a parameter file; attributes read and write the keys
/// (`p.Jp *= 1.1`), every edit is validated like a file.
#[pyclass(name = "Params", module = "qube")]
#[derive(Clone)]
struct PyParams {
    inner: Params,
}

/// The file name edits are reported against.
const PARAMS_EDIT: &str = "Params";

impl PyParams {
    fn keys() -> Vec<String> {
        match serde_json::to_value(Params::default()) {
            Ok(serde_json::Value::Object(o)) => o.keys().cloned().collect(),
            _ => Vec::new(),
        }
    }

    fn set(&mut self, name: &str, value: Option<f64>) -> PyResult<()> {
        if !Self::keys().iter().any(|k| k == name) {
            return Err(PyAttributeError::new_err(format!(
                "Params has no key `{name}` (keys: {})",
                Self::keys().join(", ")
            )));
        }
        let mut v = serde_json::to_value(self.inner).map_err(err)?;
        let o = v.as_object_mut().expect("Params serialises to an object");
        match value {
            Some(x) => o.insert(name.to_string(), serde_json::json!(x)),
            None => o.remove(name),
        };
        let p: Params = serde_json::from_value(v)
            .map_err(|e| config(format!("{PARAMS_EDIT}: key `{name}`: {e}")))?;
        p.validate(Path::new(PARAMS_EDIT)).map_err(Error::from)?;
        self.inner = p;
        Ok(())
    }
}

#[pymethods]
impl PyParams {
    #[new]
    #[pyo3(signature = (**keys))]
    fn new(keys: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        let mut p = PyParams {
            inner: Params::default(),
        };
        if let Some(kw) = keys {
            for (k, v) in kw.iter() {
                p.set(&k.extract::<String>()?, v.extract::<Option<f64>>()?)?;
            }
        }
        Ok(p)
    }

    /// Read and validate a parameter file (TOML, as `qube params` prints it).
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Self> {
        Ok(PyParams {
            inner: Params::load(&path).map_err(Error::from)?,
        })
    }

    /// Write the parameter file (documented TOML).
    fn save(&self, path: PathBuf) -> PyResult<()> {
        Ok(self.inner.save(&path).map_err(Error::from)?)
    }

    /// The parameter file's text.
    fn to_toml(&self) -> String {
        self.inner.to_toml()
    }

    /// Every key and value.
    fn to_dict(&self, py: Python<'_>) -> PyResult<PyObject> {
        json_py(py, &self.inner)
    }

    /// The theta-axis inertia used by the model (`Jtot`, or computed when absent).
    fn jtot(&self) -> f64 {
        self.inner.jtot()
    }

    fn __getattr__(&self, name: &str) -> PyResult<Option<f64>> {
        let v = serde_json::to_value(self.inner).map_err(err)?;
        match v.get(name) {
            Some(x) => Ok(x.as_f64()),
            None if Self::keys().iter().any(|k| k == name) => Ok(None),
            None => Err(PyAttributeError::new_err(format!(
                "Params has no key `{name}`"
            ))),
        }
    }

    fn __setattr__(&mut self, name: &str, value: Option<f64>) -> PyResult<()> {
        self.set(name, value)
    }

    fn __eq__(&self, other: &Self) -> bool {
        self.inner == other.inner
    }

    fn __repr__(&self) -> String {
        let v = serde_json::to_value(self.inner).unwrap_or_default();
        let body = v
            .as_object()
            .map(|o| {
                o.iter()
                    .map(|(k, x)| format!("{k}={x}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            })
            .unwrap_or_default();
        format!("Params({body})")
    }
}

/// `params=`: None (the defaults), a `Params`, or a parameter file path.
fn params_arg(p: Option<&Bound<'_, PyAny>>) -> PyResult<Params> {
    match p {
        None => Ok(Params::default()),
        Some(o) if o.is_none() => Ok(Params::default()),
        Some(o) => {
            if let Ok(pp) = o.extract::<PyRef<'_, PyParams>>() {
                Ok(pp.inner)
            } else {
                let path: PathBuf = o.extract().map_err(|_| {
                    PyValueError::new_err("params: give a qube.Params or a parameter file path")
                })?;
                Ok(Params::load(&path).map_err(Error::from)?)
            }
        }
    }
}

/// Linearise about an equilibrium (`at="down"` hanging or `"up"` upright): `A` (4x4), `B`
/// (4,), `poles`, `zeros_theta`, `zeros_alpha` (complex arrays), as `qube linearize`.
#[pyfunction]
#[pyo3(signature = (at = "up", params = None))]
fn linearize(py: Python<'_>, at: &str, params: Option<&Bound<'_, PyAny>>) -> PyResult<PyObject> {
    let eq = match at {
        "up" => Equilibrium::Up,
        "down" => Equilibrium::Down,
        other => {
            return Err(PyValueError::new_err(format!(
                "at: expected \"up\" or \"down\", got {other:?}"
            )))
        }
    };
    let p = params_arg(params)?;
    let lm = LinearModel::at_equilibrium(&Model::new(&p), eq);
    let d = PyDict::new(py);
    d.set_item("at", eq.name())?;
    let a: Vec<[f64; 4]> = (0..4)
        .map(|i| [lm.a[(i, 0)], lm.a[(i, 1)], lm.a[(i, 2)], lm.a[(i, 3)]])
        .collect();
    d.set_item("A", arr_n4(py, a.into_iter())?)?;
    d.set_item("B", arr1(py, &[lm.b[0], lm.b[1], lm.b[2], lm.b[3]]))?;
    d.set_item("poles", carr(py, &lm.poles().map_err(Error::from)?))?;
    d.set_item(
        "zeros_theta",
        carr(py, &lm.zeros(Output::Theta).map_err(Error::from)?),
    )?;
    d.set_item(
        "zeros_alpha",
        carr(py, &lm.zeros(Output::Alpha).map_err(Error::from)?),
    )?;
    Ok(d.into_any().unbind())
}

/// Every gain of the report's sections 6, 8 and 9 with its closed-loop poles, as
/// `qube design --json` prints it (`design=`: a design file overriding weights and poles).
#[pyfunction]
#[pyo3(signature = (params = None, design = None))]
fn designs(
    py: Python<'_>,
    params: Option<&Bound<'_, PyAny>>,
    design: Option<PathBuf>,
) -> PyResult<PyObject> {
    let p = params_arg(params)?;
    let spec = match &design {
        Some(f) => DesignSpec::load(f).map_err(Error::from)?,
        None => DesignSpec::default(),
    };
    let d = Designs::compute(&p, &spec).map_err(Error::from)?;
    json_py(py, &d.report())
}

// ---------------------------------------------------------------------------------------
// FHOCP
// ---------------------------------------------------------------------------------------

/// A solved FHOCP: the trajectory file's content (`qube fhocp --out`), arrays as numpy.
#[pyclass(name = "Trajectory", module = "qube")]
struct PyTrajectory {
    inner: Trajectory,
}

#[pymethods]
impl PyTrajectory {
    /// Read a trajectory file.
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Self> {
        Ok(PyTrajectory {
            inner: Trajectory::load(&path).map_err(Error::from)?,
        })
    }
    /// Write the trajectory file (JSON, what `qube fhocp --out` writes).
    fn save(&self, path: PathBuf) -> PyResult<()> {
        Ok(self.inner.save(&path).map_err(Error::from)?)
    }
    /// The summary object (`qube fhocp --json`).
    fn summary(&self, py: Python<'_>) -> PyResult<PyObject> {
        json_py(py, &self.inner.summary())
    }
    /// SQP status (`"Solved"`, `"MaxIterations"`, ...), as the CLI prints it.
    #[getter]
    fn status(&self) -> String {
        format!("{:?}", self.inner.status)
    }
    /// The SQP converged (`status == "Solved"`).
    #[getter]
    fn converged(&self) -> bool {
        self.inner.status == SqpStatus::Solved
    }
    #[getter]
    fn iterations(&self) -> usize {
        self.inner.iterations
    }
    /// Solve time measured inside the solver [s] (what the CLI prints).
    #[getter]
    fn solve_time_s(&self) -> f64 {
        self.inner.solve_time_s
    }
    #[getter]
    fn cost(&self) -> f64 {
        self.inner.cost
    }
    /// KKT residuals: stationarity, feasibility, complementarity.
    #[getter]
    fn kkt(&self, py: Python<'_>) -> PyResult<PyObject> {
        json_py(py, &self.inner.kkt)
    }
    #[getter]
    fn init(&self) -> String {
        self.inner.init.clone()
    }
    #[getter]
    fn min_time_s(&self) -> Option<f64> {
        self.inner.min_time_s
    }
    #[getter]
    fn dt(&self) -> f64 {
        self.inner.dt
    }
    #[getter]
    fn horizon(&self) -> f64 {
        self.inner.horizon()
    }
    /// Node times (N + 1,) [s].
    #[getter]
    fn t(&self, py: Python<'_>) -> PyObject {
        arr1(py, &self.inner.t)
    }
    /// Voltage per interval (N,) [V].
    #[getter]
    fn u(&self, py: Python<'_>) -> PyObject {
        arr1(py, &self.inner.u)
    }
    /// Nodes (N + 1, 4): theta, alpha, theta_dot, alpha_dot.
    #[getter]
    fn x(&self, py: Python<'_>) -> PyResult<PyObject> {
        arr_n4(py, self.inner.x.iter().copied())
    }
    /// The voltage sequence re-simulated on the fine grid: `t`, `u`, `x`, maxima.
    #[getter]
    fn resim(&self, py: Python<'_>) -> PyResult<PyObject> {
        let r = &self.inner.resim;
        let d = PyDict::new(py);
        d.set_item("dt", r.dt)?;
        d.set_item("t", arr1(py, &r.t))?;
        d.set_item("u", arr1(py, &r.u))?;
        d.set_item("x", arr_n4(py, r.x.iter().copied())?)?;
        d.set_item("max_abs_theta", r.max_abs_theta)?;
        d.set_item("max_abs_voltage", r.max_abs_voltage)?;
        Ok(d.into_any().unbind())
    }
    /// The parameters it was solved with.
    #[getter]
    fn params(&self) -> PyParams {
        PyParams {
            inner: self.inner.params,
        }
    }
    fn __repr__(&self) -> String {
        format!(
            "Trajectory(status={:?}, cost={}, iterations={}, horizon={} s)",
            self.inner.status,
            self.inner.cost,
            self.inner.iterations,
            self.inner.horizon()
        )
    }
}

/// `problem=`: None (the report's problem), a problem file path, or a dict of keys (nested
/// tables as dicts, every key optional), validated like a file.
fn problem_arg(py: Python<'_>, p: Option<&Bound<'_, PyAny>>) -> PyResult<Problem> {
    let Some(o) = p.filter(|o| !o.is_none()) else {
        return Ok(Problem::default());
    };
    if o.is_instance_of::<PyDict>() {
        let text: String = py.import("json")?.call_method1("dumps", (o,))?.extract()?;
        let file = Path::new("problem");
        let pr: Problem =
            serde_json::from_str(&text).map_err(|e| config(format!("problem: {e}")))?;
        pr.validate(file).map_err(Error::from)?;
        return Ok(pr);
    }
    let path: PathBuf = o.extract().map_err(|_| {
        PyValueError::new_err("problem: give a problem file path or a dict of its keys")
    })?;
    Ok(Problem::load(&path).map_err(Error::from)?)
}

fn settings(max_iter: usize, tol: f64) -> PyResult<SqpSettings> {
    let s = SqpSettings {
        max_iter,
        kkt_tol: tol,
        ..SqpSettings::default()
    };
    s.validate().map_err(Error::from)?;
    Ok(s)
}

/// Solve the report's FHOCP (section 12) or a variant by multiple-shooting SQP, as
/// `qube fhocp` does (native Riccati QP with Clarabel fallback, horizon continuation from
/// the cold starts).
///
/// `init`: `"ramp"` (default), `"zero"`, a trajectory file path or a `Trajectory` to warm
/// start from. Returns a `Trajectory`; non-convergence is its `status`, not an exception.
#[pyfunction]
#[pyo3(signature = (problem = None, params = None, init = None, max_iter = 1000, tol = 1e-6, continuation = true))]
fn fhocp(
    py: Python<'_>,
    problem: Option<&Bound<'_, PyAny>>,
    params: Option<&Bound<'_, PyAny>>,
    init: Option<&Bound<'_, PyAny>>,
    max_iter: usize,
    tol: f64,
    continuation: bool,
) -> PyResult<PyTrajectory> {
    let problem = problem_arg(py, problem)?;
    let params = params_arg(params)?;
    let settings = settings(max_iter, tol)?;
    let (init, label) = match init.filter(|o| !o.is_none()) {
        None => (Init::Ramp, "ramp".to_string()),
        Some(o) => {
            if let Ok(t) = o.extract::<PyRef<'_, PyTrajectory>>() {
                (
                    Init::Trajectory(Box::new(t.inner.clone())),
                    "trajectory".into(),
                )
            } else {
                let s: String = o.extract::<PathBuf>()?.display().to_string();
                match s.as_str() {
                    "zero" => (Init::Zero, s),
                    "ramp" => (Init::Ramp, s),
                    path => (
                        Init::Trajectory(Box::new(Trajectory::load(path).map_err(Error::from)?)),
                        format!("file:{path}"),
                    ),
                }
            }
        }
    };
    let mut tr = py
        .allow_threads(|| {
            ocp::solve_with(
                &problem,
                &params,
                &init,
                settings,
                continuation,
                ocp::NativeWithFallback::new(problem.intervals),
                |_| {},
            )
        })
        .map_err(Error::from)?;
    tr.init = label;
    Ok(PyTrajectory { inner: tr })
}

/// The minimum-time swing-up (`qube fhocp --min-time`): bisection on the horizon with the
/// terminal state fixed (the problem's `[min_time]` table). `min_time_s` holds the time.
#[pyfunction]
#[pyo3(signature = (problem = None, params = None, max_iter = 1000, tol = 1e-6))]
fn min_time(
    py: Python<'_>,
    problem: Option<&Bound<'_, PyAny>>,
    params: Option<&Bound<'_, PyAny>>,
    max_iter: usize,
    tol: f64,
) -> PyResult<PyTrajectory> {
    let problem = problem_arg(py, problem)?;
    let params = params_arg(params)?;
    let settings = settings(max_iter, tol)?;
    let tr = py
        .allow_threads(|| ocp::min_time(&problem, &params, settings, |_, _| {}))
        .map_err(Error::from)?;
    Ok(PyTrajectory { inner: tr })
}

// ---------------------------------------------------------------------------------------
// A Python controller
// ---------------------------------------------------------------------------------------

/// What a Python controller sees each tick (the runtime's `ControlInput`).
#[pyclass(name = "ControlInput", module = "qube", frozen)]
struct PyControlInput {
    /// Time since the start of the run [s].
    #[pyo3(get)]
    t: f64,
    /// Tick index.
    #[pyo3(get)]
    k: u64,
    /// State estimate (theta, alpha, theta_dot, alpha_dot); alpha unwrapped, 0 hanging.
    #[pyo3(get)]
    x: (f64, f64, f64, f64),
    #[pyo3(get)]
    theta_meas: f64,
    #[pyo3(get)]
    alpha_meas: f64,
    #[pyo3(get)]
    theta_ref: f64,
    #[pyo3(get)]
    theta_ref_dot: f64,
    /// The voltage applied on the previous tick [V].
    #[pyo3(get)]
    u_prev: f64,
    /// The saturation the safety layer clamps to [V].
    #[pyo3(get)]
    vsat: f64,
    /// The estimator's input-disturbance estimate [V].
    #[pyo3(get)]
    u_dist: f64,
}

#[pymethods]
impl PyControlInput {
    fn __repr__(&self) -> String {
        format!(
            "ControlInput(t={}, k={}, x={:?}, theta_ref={})",
            self.t, self.k, self.x, self.theta_ref
        )
    }
}

/// The first exception a Python controller raised in a run.
type ErrorSlot = Arc<Mutex<Option<String>>>;

/// The runtime's controller trait implemented by calling back into Python (the slow path,
/// for prototyping): `update(inp) -> float | None` is the callable itself or its `update`
/// method, `engage(x, t)` is called when the supervisor engages it if the object has one.
/// `None` or an exception is a failed tick: the supervisor falls back to the stabiliser (the
/// exception text is kept for the result). The GIL is held only inside the callback.
struct PyController {
    obj: Py<PyAny>,
    errors: ErrorSlot,
}

impl PyController {
    fn record(&self, py: Python<'_>, e: PyErr) {
        let text = format!("{}", e.value(py));
        let name = e
            .get_type(py)
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "Exception".into());
        if let Ok(mut slot) = self.errors.lock() {
            slot.get_or_insert_with(|| format!("{name}: {text}"));
        }
    }
}

impl Controller for PyController {
    fn name(&self) -> &'static str {
        "python"
    }

    fn engage(&mut self, x: &State, t: f64) {
        Python::with_gil(|py| {
            let o = self.obj.bind(py);
            if o.hasattr("engage").unwrap_or(false) {
                if let Err(e) = o.call_method1("engage", ((x[0], x[1], x[2], x[3]), t)) {
                    self.record(py, e);
                }
            }
        })
    }

    fn update(&mut self, i: &RtInput) -> Outcome {
        Python::with_gil(|py| {
            let inp = PyControlInput {
                t: i.t,
                k: i.k,
                x: (i.x[0], i.x[1], i.x[2], i.x[3]),
                theta_meas: i.theta_meas,
                alpha_meas: i.alpha_meas,
                theta_ref: i.theta_ref,
                theta_ref_dot: i.theta_ref_dot,
                u_prev: i.u_prev,
                vsat: i.vsat,
                u_dist: i.u_dist,
            };
            let o = self.obj.bind(py);
            let r = if o.is_callable() {
                o.call1((inp,))
            } else {
                o.call_method1("update", (inp,))
            };
            match r.and_then(|v| v.extract::<Option<f64>>()) {
                Ok(Some(v)) => Outcome::Command(v),
                Ok(None) => Outcome::Failed("python controller returned None"),
                Err(e) => {
                    self.record(py, e);
                    Outcome::Failed("python controller raised")
                }
            }
        })
    }
}

/// The slots of the controller stack a Python controller can take.
const SLOTS: [&str; 5] = ["swingup", "balance", "stabiliser", "recovery", "tracker"];

/// Put a Python controller into a slot of the stack.
fn install(ctl: &mut Controllers, slot: &str, c: PyController) -> Result<(), UnknownSlot> {
    let b: Box<dyn Controller> = Box::new(c);
    match slot {
        "swingup" => ctl.swingup = Some(b),
        "balance" => ctl.balance = Some(b),
        "stabiliser" => ctl.stabiliser = Some(b),
        "recovery" => ctl.recovery = Some(b),
        "tracker" => ctl.tracker = Some(b),
        other => return Err(UnknownSlot(other.to_string())),
    }
    Ok(())
}

/// A slot name that is none of [`SLOTS`] (raised as `ValueError`, an argument's error).
#[derive(Debug, thiserror::Error)]
#[error("slot: expected one of {slots}, got `{0}`", slots = SLOTS.join(", "))]
struct UnknownSlot(String);

fn check_controller(py: Python<'_>, c: &Py<PyAny>, slot: &str) -> PyResult<()> {
    let o = c.bind(py);
    if !o.is_callable() && !o.hasattr("update")? {
        return Err(PyValueError::new_err(
            "controller: give a callable f(inp) -> volts or an object with update(inp)",
        ));
    }
    if !SLOTS.contains(&slot) {
        return Err(PyValueError::new_err(UnknownSlot(slot.into()).to_string()));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Scenario runs
// ---------------------------------------------------------------------------------------

fn load_scenario(scenario: &Path, duration: Option<f64>) -> PyResult<ScenarioFile> {
    let sf = ScenarioFile::load(scenario).map_err(Error::from)?;
    Ok(match duration {
        Some(d) => sf.with_duration(d).map_err(Error::from)?,
        None => sf,
    })
}

/// The trace as arrays: `t`, `x` (true state, n x 4), `est` (n x 4), `theta_ref`,
/// `v_requested`, `v_applied`, `mode` (names), `mode_index`.
fn trace_dict(py: Python<'_>, r: &RunResult) -> PyResult<PyObject> {
    let tr = r.engine.trace();
    let d = PyDict::new(py);
    let col =
        |f: fn(&qube_runtime::rt::TraceRow) -> f64| -> Vec<f64> { tr.iter().map(f).collect() };
    d.set_item("t", arr1(py, &col(|r| r.t)))?;
    d.set_item("x", arr_n4(py, tr.iter().map(|r| r.x))?)?;
    d.set_item("est", arr_n4(py, tr.iter().map(|r| r.est))?)?;
    d.set_item("theta_ref", arr1(py, &col(|r| r.theta_ref)))?;
    d.set_item("v_requested", arr1(py, &col(|r| r.v_requested)))?;
    d.set_item("v_applied", arr1(py, &col(|r| r.v_applied)))?;
    let modes: Vec<&str> = tr.iter().map(|r| r.mode.as_str()).collect();
    d.set_item("mode", PyList::new(py, modes)?)?;
    let idx: Vec<u8> = tr.iter().map(|r| r.mode.index()).collect();
    d.set_item("mode_index", PyArray1::from_vec(py, idx))?;
    Ok(d.into_any().unbind())
}

fn run_dict(py: Python<'_>, r: &RunResult, controller_error: Option<String>) -> PyResult<PyObject> {
    let d = PyDict::new(py);
    d.set_item("summary", json_py(py, &r.summary)?)?;
    d.set_item("trace", trace_dict(py, r)?)?;
    d.set_item("trace_hash", r.summary.trace_hash)?;
    d.set_item("controller_error", controller_error)?;
    Ok(d.into_any().unbind())
}

/// Run a scenario file in simulated time, optionally with a Python controller in one slot of
/// its stack (`slot`: `swingup` (default), `balance`, `stabiliser`, `recovery`, `tracker`),
/// inside the scenario's supervisor, estimators and safety layer (the stabiliser stays the
/// fallback unless `slot="stabiliser"`).
///
/// Returns `{"summary": dict (as `qube run --json`), "trace": arrays, "trace_hash": int,
/// "controller_error": first exception the controller raised or None}`. `log`: write the
/// MCAP log there. `duration`: override the scenario's length [s].
#[pyfunction]
#[pyo3(signature = (scenario, controller = None, slot = "swingup", duration = None, log = None))]
fn simulate(
    py: Python<'_>,
    scenario: PathBuf,
    controller: Option<Py<PyAny>>,
    slot: &str,
    duration: Option<f64>,
    log: Option<PathBuf>,
) -> PyResult<PyObject> {
    let sf = load_scenario(&scenario, duration)?;
    let opts = RunOptions {
        log,
        realtime: false,
        ..RunOptions::default()
    };
    let stop = AtomicBool::new(false);
    let controller = controller.filter(|c| !c.is_none(py));
    if let Some(obj) = &controller {
        check_controller(py, obj, slot)?;
    }
    let errors = ErrorSlot::default();
    // The stages of `run_scenario` (simulated clock: no QP budget on the wall clock), with
    // the Python controller put into its slot between building the stack and the engine.
    let (mut ctl, artefacts) = sf
        .build_controllers_for(false)
        .map_err(|source| ScenarioError::Build {
            file: sf.path.display().to_string(),
            source: Box::new(source),
        })
        .map_err(Error::from)?;
    if let Some(obj) = controller {
        install(
            &mut ctl,
            slot,
            PyController {
                obj,
                errors: errors.clone(),
            },
        )
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    }
    let r = py.allow_threads(|| -> Result<RunResult, Error> {
        let engine = sf.build_engine_from(ctl, Telemetry::disabled(), false)?;
        let mut dev = sf.build_sim()?;
        run_engine_on(&sf, &mut dev, engine, artefacts, &opts, &stop).map_err(Error::of_run)
    })?;
    let e = errors.lock().ok().and_then(|g| g.clone());
    run_dict(py, &r, e)
}

/// Run a scenario file as `qube run FILE` does (simulated time; no plot): the result of
/// [`simulate`] without a controller.
#[pyfunction]
#[pyo3(signature = (scenario, duration = None, log = None))]
fn run(
    py: Python<'_>,
    scenario: PathBuf,
    duration: Option<f64>,
    log: Option<PathBuf>,
) -> PyResult<PyObject> {
    simulate(py, scenario, None, "swingup", duration, log)
}

// ---------------------------------------------------------------------------------------
// Campaigns
// ---------------------------------------------------------------------------------------

/// Run a campaign file (`qube campaign FILE --runs N --threads T`): returns
/// `{"aggregate": dict (as `--json` prints it, without failure artefacts), "outcomes": [one
/// dict per run, in index order]}`. `controller`/`slot` put a Python controller into every
/// run's stack, as in [`simulate`] (the runs then take turns at the GIL).
#[pyfunction]
#[pyo3(signature = (file, runs = None, threads = None, controller = None, slot = "swingup"))]
fn campaign(
    py: Python<'_>,
    file: PathBuf,
    runs: Option<u64>,
    threads: Option<usize>,
    controller: Option<Py<PyAny>>,
    slot: &str,
) -> PyResult<PyObject> {
    let mut c = Campaign::load(&file).map_err(Error::from)?;
    if let Some(n) = runs {
        if n == 0 {
            return Err(config("runs: must be >= 1".into()));
        }
        c.spec.runs = n;
    }
    let threads = match threads {
        Some(0) => return Err(config("threads: must be >= 1".into())),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let controller = controller.filter(|c| !c.is_none(py));
    if let Some(o) = &controller {
        check_controller(py, o, slot)?;
    }
    let errors = ErrorSlot::default();
    let hook = |_: &ScenarioFile, ctl: &mut Controllers| -> Result<(), qcampaign::HookError> {
        match &controller {
            None => Ok(()),
            Some(o) => {
                let obj = Python::with_gil(|py| o.clone_ref(py));
                Ok(install(
                    ctl,
                    slot,
                    PyController {
                        obj,
                        errors: errors.clone(),
                    },
                )?)
            }
        }
    };
    let hook: &qcampaign::StackHook = &hook;
    let stop = AtomicBool::new(false);
    let (outs, wall) = py.allow_threads(|| -> Result<(Vec<RunOutcome>, f64), Error> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| Error::Run(format!("cannot start {threads} threads: {e}").into()))?;
        let t0 = std::time::Instant::now();
        let outs = pool
            .install(|| qcampaign::run_range_with(&c, 0..c.spec.runs, &stop, &|_| {}, Some(hook)))
            .map_err(Error::of_campaign_run)?;
        Ok((outs, t0.elapsed().as_secs_f64()))
    })?;
    let agg = qcampaign::aggregate(&c.name(), c.fingerprint, &outs, wall);
    let d = PyDict::new(py);
    d.set_item("aggregate", json_py(py, &agg)?)?;
    d.set_item("outcomes", json_py(py, &outs)?)?;
    d.set_item(
        "controller_error",
        errors.lock().ok().and_then(|g| g.clone()),
    )?;
    Ok(d.into_any().unbind())
}

// ---------------------------------------------------------------------------------------
// Logs
// ---------------------------------------------------------------------------------------

/// Every channel of an MCAP log as arrays: `{"channels": {topic: {field: array (numbers) or
/// list (strings)}}, "metadata": {record: {key: value}}, "truncated": bool}`.
#[pyfunction]
fn read_log(py: Python<'_>, path: PathBuf) -> PyResult<PyObject> {
    let ch = py
        .allow_threads(|| qlog::read_channels(&path))
        .map_err(Error::from)?;
    let chans = PyDict::new(py);
    for (topic, cols) in &ch.channels {
        let d = PyDict::new(py);
        for (k, c) in cols {
            match c {
                Column::Number(v) => d.set_item(k, arr1(py, v))?,
                Column::Text(v) => d.set_item(k, PyList::new(py, v)?)?,
            }
        }
        chans.set_item(topic, d)?;
    }
    let out = PyDict::new(py);
    out.set_item("channels", chans)?;
    out.set_item("metadata", json_py(py, &ch.metadata)?)?;
    out.set_item("truncated", ch.truncated)?;
    Ok(out.into_any().unbind())
}

#[pymodule]
fn _qube(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("QubeError", m.py().get_type::<QubeError>())?;
    m.add("ConfigError", m.py().get_type::<ConfigError>())?;
    m.add("FileError", m.py().get_type::<FileError>())?;
    m.add("SolverError", m.py().get_type::<SolverError>())?;
    m.add("RunError", m.py().get_type::<RunError>())?;
    m.add_class::<PyParams>()?;
    m.add_class::<PyTrajectory>()?;
    m.add_class::<PyControlInput>()?;
    m.add_function(wrap_pyfunction!(linearize, m)?)?;
    m.add_function(wrap_pyfunction!(designs, m)?)?;
    m.add_function(wrap_pyfunction!(fhocp, m)?)?;
    m.add_function(wrap_pyfunction!(min_time, m)?)?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(campaign, m)?)?;
    m.add_function(wrap_pyfunction!(read_log, m)?)?;
    Ok(())
}
