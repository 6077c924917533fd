//! `marl._kernel`: the thin Python binding of the `swimmers` core.
//!
//! Converts and checks Python inputs, runs the core with the GIL released, maps the core's
//! errors to `ValueError` (`RuntimeError` for stepping a finished episode). Nothing else.

use numpy::ndarray::{Array1, Array2, Array3, Array4};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArray4, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyRuntimeWarning, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString};
use swimmers::batch::{for_each_system, grain};
use swimmers::settings::{self, Kind, Settings, Value, SETTINGS};
use swimmers::{
    chain_bytes, joint, state_dim, Chain, FieldKind, Outcome, SwimmerError, Task, TaskSnapshot, MAX_COLLOCATED_SWIMMERS, MAX_SWIMMERS,
};

fn to_py(e: SwimmerError) -> PyErr {
    match e {
        SwimmerError::EpisodeOver => PyRuntimeError::new_err(e.to_string()),
        _ => PyValueError::new_err(e.to_string()),
    }
}

/// Whether a Python object is a bool (Python's or numpy's), which Python would otherwise
/// take for the integers 0 and 1.
fn is_bool(value: &Bound<'_, PyAny>) -> bool {
    value.is_instance_of::<PyBool>() || value.get_type().name().map(|n| n == "bool" || n == "bool_").unwrap_or(false)
}

/// A non-negative integer argument (Python or numpy integer, not a bool), or a ValueError
/// naming it: never an OverflowError or a TypeError.
fn count(name: &str, value: &Bound<'_, PyAny>, low: u64, high: u64) -> PyResult<u64> {
    let bad = || PyValueError::new_err(format!("{name} must be an integer in [{low}, {high}], got {}", shown(value)));
    if is_bool(value) || value.is_instance_of::<PyFloat>() || value.is_instance_of::<PyString>() {
        return Err(bad());
    }
    let v: u64 = value.extract().map_err(|_| bad())?;
    if !(low..=high).contains(&v) {
        return Err(bad());
    }
    Ok(v)
}

fn shown(value: &Bound<'_, PyAny>) -> String {
    value.repr().map(|r| r.to_string()).unwrap_or_else(|_| "an object".to_string())
}

/// A setting's value from a Python object of the right kind, or a ValueError naming both.
fn value_of(setting: &settings::Setting, value: &Bound<'_, PyAny>) -> PyResult<Value> {
    let bad = || PyValueError::new_err(format!("{} must be {}, got {}", setting.name, setting.expected(), shown(value)));
    Ok(match setting.kind {
        Kind::Number => {
            if is_bool(value) || value.is_instance_of::<PyString>() {
                return Err(bad());
            }
            Value::Number(value.extract().map_err(|_| bad())?)
        }
        Kind::Count => Value::Count(count(setting.name, value, 0, u64::MAX)?),
        Kind::Flag if is_bool(value) => Value::Flag(value.extract().map_err(|_| bad())?),
        Kind::Flag => return Err(bad()),
        Kind::Name(_) if value.is_instance_of::<PyString>() => Value::Name(value.extract().map_err(|_| bad())?),
        Kind::Name(_) => return Err(bad()),
    })
}

/// Physics (and, for a task, task) parameters from keyword arguments named as the core's
/// settings (`swimmers::settings`); what is not given keeps the core's default. Validated.
fn settings_from(kwargs: Option<&Bound<'_, PyDict>>, task: bool) -> PyResult<Settings> {
    let mut s = Settings::default();
    if let Some(kw) = kwargs {
        for (key, v) in kw.iter() {
            let name: String = key.extract()?;
            let setting = settings::find(&name).filter(|st| task || !st.task).ok_or_else(|| {
                let known: Vec<&str> = SETTINGS.iter().filter(|st| task || !st.task).map(|st| st.name).collect();
                PyValueError::new_err(format!("unknown setting {name:?}: expected one of {known:?}"))
            })?;
            setting.set(&mut s, value_of(setting, &v)?).map_err(to_py)?;
        }
    }
    s.swimmer.validate().map_err(to_py)?;
    if task {
        s.task.validate_with(&s.swimmer).map_err(to_py)?;
    }
    Ok(s)
}

/// The settings by their Python names (the task's too when `task`).
fn settings_dict<'py>(py: Python<'py>, s: &Settings, task: bool) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for setting in SETTINGS.iter().filter(|st| task || !st.task) {
        match setting.get(s) {
            Value::Number(x) => d.set_item(setting.name, x)?,
            Value::Count(x) => d.set_item(setting.name, x)?,
            Value::Flag(x) => d.set_item(setting.name, x)?,
            Value::Name(x) => d.set_item(setting.name, x)?,
        }
    }
    Ok(d)
}

/// The core's defaults of every physics and task parameter, by the keyword names that
/// `TaskBatch` and `Swimmers` take, in the core's order (`marl.config.SwimmerConfig` is built
/// from it).
#[pyfunction]
fn defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    settings_dict(py, &Settings::default(), true)
}

/// Checks the settings of a task of `n_swimmers` (keywords as `TaskBatch`'s) without building
/// one (no step table): ValueError naming the first bad value.
#[pyfunction]
#[pyo3(signature = (n_swimmers, **params))]
fn check_settings(n_swimmers: &Bound<'_, PyAny>, params: Option<&Bound<'_, PyDict>>) -> PyResult<()> {
    count("n_swimmers", n_swimmers, 1, MAX_SWIMMERS as u64)?;
    settings_from(params, true).map(|_| ())
}

/// Length of the joint state of `n` swimmers: 2N arm states, then N - 1 gaps.
#[pyfunction(name = "state_dim")]
fn py_state_dim(n: &Bound<'_, PyAny>) -> PyResult<usize> {
    Ok(state_dim(count("n", n, 1, MAX_SWIMMERS as u64)? as usize))
}

/// The fields of one swimmer's observation, in column order, for the sensing options: a list
/// of dicts with ``name``, ``column``, ``kind`` ("arm", "gap" or "flag"), ``low``, ``high`` and
/// ``absent`` (its value where the swimmer has no neighbour on that side, None for its own
/// arms).
#[pyfunction]
#[pyo3(signature = (sense_neighbour_arms=None, sense_chain_ends=None))]
fn observation_fields<'py>(
    py: Python<'py>,
    sense_neighbour_arms: Option<&Bound<'py, PyAny>>,
    sense_chain_ends: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyList>> {
    let mut s = Settings::default();
    for (name, v) in [("sense_neighbour_arms", sense_neighbour_arms), ("sense_chain_ends", sense_chain_ends)] {
        if let Some(v) = v {
            let setting = settings::find(name).expect("a core setting");
            setting.set(&mut s, value_of(setting, v)?).map_err(to_py)?;
        }
    }
    let list = PyList::empty(py);
    for (column, f) in s.task.sensing.fields().iter().enumerate() {
        let d = PyDict::new(py);
        d.set_item("name", f.name)?;
        d.set_item("column", column)?;
        d.set_item(
            "kind",
            match f.kind {
                FieldKind::Arm => "arm",
                FieldKind::Gap => "gap",
                FieldKind::Flag => "flag",
            },
        )?;
        d.set_item("low", 0.0)?;
        d.set_item("high", 1.0)?;
        d.set_item("absent", f.absent)?;
        list.append(d)?;
    }
    Ok(list)
}

/// Per-swimmer action codes (..., N) int64 of joint actions (...) int64 (`swimmers::joint`'s
/// order); an index out of range is a ValueError naming it.
#[pyfunction]
fn decode_joint<'py>(
    py: Python<'py>,
    actions: numpy::PyReadonlyArrayDyn<'py, i64>,
    n_swimmers: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let n = count("n_swimmers", n_swimmers, 1, joint::MAX_JOINT_SWIMMERS as u64)? as usize;
    let a = actions.as_array();
    let mut out = Vec::with_capacity(a.len() * n);
    let mut codes = vec![0i64; n];
    for &j in a.iter() {
        joint::decode(j, &mut codes).map_err(to_py)?;
        out.extend_from_slice(&codes);
    }
    let mut shape = a.shape().to_vec();
    shape.push(n);
    Ok(numpy::ndarray::ArrayD::from_shape_vec(shape, out).expect("shape").into_pyarray(py).into_any())
}

/// Joint actions (...) int64 of per-swimmer codes (..., N) int64; "all idle" has no index.
#[pyfunction]
fn encode_joint<'py>(py: Python<'py>, actions: numpy::PyReadonlyArrayDyn<'py, i64>) -> PyResult<Bound<'py, PyAny>> {
    let a = actions.as_array();
    let shape = a.shape();
    let n = *shape
        .last()
        .filter(|&&n| n > 0)
        .ok_or_else(|| PyValueError::new_err(format!("actions must have shape (..., N) with N >= 1, got {shape:?}")))?;
    let flat: Vec<i64> = a.iter().copied().collect();
    let out = flat.chunks(n).map(joint::encode).collect::<Result<Vec<i64>, _>>().map_err(to_py)?;
    Ok(numpy::ndarray::ArrayD::from_shape_vec(shape[..shape.len() - 1].to_vec(), out).expect("shape").into_pyarray(py).into_any())
}

/// Largest memory a batch may ask for; above it the constructor refuses with the figure.
const MAX_BATCH_BYTES: u128 = 16 << 30;

/// Refuses a batch whose chains would need more than `MAX_BATCH_BYTES`.
fn check_batch_memory(batch: usize, n: usize) -> PyResult<()> {
    let bytes = (batch as u128).saturating_mul(chain_bytes(n) + 256);
    if bytes > MAX_BATCH_BYTES {
        return Err(PyValueError::new_err(format!(
            "a batch of {batch} systems of {n} swimmers would need about {:.1} GiB; expected at most {} GiB (fewer systems or swimmers)",
            bytes as f64 / (1u64 << 30) as f64,
            MAX_BATCH_BYTES >> 30
        )));
    }
    Ok(())
}

/// Says that chains longer than collocation serves step with RK4 (about 100x slower).
fn warn_if_slow(py: Python<'_>, n: usize, integrator_is_rk4: bool) -> PyResult<()> {
    if n > MAX_COLLOCATED_SWIMMERS && !integrator_is_rk4 {
        let msg = std::ffi::CString::new(format!(
            "chains of more than {MAX_COLLOCATED_SWIMMERS} swimmers (here {n}) step with RK4 x substeps instead of collocation: about 100x slower per step"
        ))
        .expect("no NUL");
        PyErr::warn(py, &py.get_type::<PyRuntimeWarning>(), &msg, 1)?;
    }
    Ok(())
}

/// Reads an int64 array of shape `shape` into a flat vector.
fn read_i64(name: &str, actions: &Bound<'_, PyAny>, shape: &[usize]) -> PyResult<Vec<i64>> {
    let expected =
        format!("({})", shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ") + if shape.len() == 1 { "," } else { "" });
    let arr: numpy::PyReadonlyArrayDyn<i64> = actions.extract().map_err(|_| {
        let desc = match actions.getattr("dtype") {
            Ok(d) => format!("an array of dtype {d} and shape {}", actions.getattr("shape").map(|s| s.to_string()).unwrap_or_default()),
            Err(_) => actions.get_type().name().map(|s| s.to_string()).unwrap_or_default(),
        };
        PyValueError::new_err(format!("{name} must be an int64 numpy array of shape {expected}, got {desc}"))
    })?;
    if arr.shape() != shape {
        return Err(PyValueError::new_err(format!("{name} must have shape {expected}, got {:?}", arr.shape())));
    }
    Ok(arr.as_array().iter().copied().collect())
}

/// Reads and checks the action codes of a batch (nothing moves on a bad one).
fn checked_actions(actions: &Bound<'_, PyAny>, batch: usize, n: usize) -> PyResult<Vec<i64>> {
    let acts = read_i64("actions", actions, &[batch, n])?;
    for (i, a) in acts.iter().enumerate() {
        swimmers::check_action(i % n, *a).map_err(|e| PyValueError::new_err(format!("system {}: {e}", i / n)))?;
    }
    Ok(acts)
}

/// Sphere positions (B, N, 3, 3): system, swimmer, sphere (rear to front), xyz.
fn positions_of<'py, 'a>(py: Python<'py>, chains: impl ExactSizeIterator<Item = &'a Chain>, n: usize) -> Bound<'py, PyArray4<f64>> {
    let b = chains.len();
    let mut out = Vec::with_capacity(b * n * 9);
    for c in chains {
        for k in 0..n {
            for x in c.sphere_x(k) {
                out.extend_from_slice(&[x, 0.0, 0.0]);
            }
        }
    }
    Array4::from_shape_vec((b, n, 3, 3), out).expect("shape").into_pyarray(py)
}

/// Gaps (B, N-1).
fn gaps_of<'py, 'a>(py: Python<'py>, chains: impl ExactSizeIterator<Item = &'a Chain>, n: usize) -> Bound<'py, PyArray2<f64>> {
    let b = chains.len();
    let v: Vec<f64> = chains.flat_map(|c| (0..n - 1).map(move |k| c.gap(k))).collect();
    Array2::from_shape_vec((b, n - 1), v).expect("shape").into_pyarray(py)
}

/// Centroids (B, N).
fn centroids_of<'py, 'a>(py: Python<'py>, chains: impl ExactSizeIterator<Item = &'a Chain>, n: usize) -> Bound<'py, PyArray2<f64>> {
    let b = chains.len();
    let v: Vec<f64> = chains.flat_map(|c| (0..n).map(move |k| c.centroid(k))).collect();
    Array2::from_shape_vec((b, n), v).expect("shape").into_pyarray(py)
}

/// A batch of `batch` independent chains of `n_swimmers` swimmers, stepped together.
///
/// `gaps` (batch, n-1) float64 and `extended` (batch, n, 2) bool give the start; swimmer 0's
/// rear sphere starts at x = 0.
#[pyclass(module = "marl._kernel")]
struct Swimmers {
    chains: Vec<Chain>,
    n: usize,
}

#[pymethods]
impl Swimmers {
    #[new]
    #[pyo3(signature = (gaps, extended, **params))]
    fn new(
        py: Python<'_>,
        gaps: PyReadonlyArray2<'_, f64>,
        extended: numpy::PyReadonlyArray3<'_, bool>,
        params: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let p = settings_from(params, false)?.swimmer;
        let ext = extended.as_array();
        let (batch, n) = (ext.shape()[0], ext.shape()[1]);
        if ext.shape()[2] != 2 || n == 0 || batch == 0 || n > MAX_SWIMMERS {
            return Err(PyValueError::new_err(format!(
                "extended must have shape (batch >= 1, 1 <= n_swimmers <= {MAX_SWIMMERS}, 2), got {:?}",
                ext.shape()
            )));
        }
        check_batch_memory(batch, n)?;
        warn_if_slow(py, n, p.integrator == swimmers::Integrator::Rk4)?;
        let g = gaps.as_array();
        if g.shape() != [batch, n - 1] {
            return Err(PyValueError::new_err(format!("gaps must have shape ({batch}, {}), got {:?}", n - 1, g.shape())));
        }
        let g: Vec<f64> = g.iter().copied().collect();
        let arms: Vec<[bool; 2]> = ext.outer_iter().flat_map(|s| s.outer_iter().map(|a| [a[0], a[1]]).collect::<Vec<_>>()).collect();
        let chains = py.detach(|| {
            let mut chains = Vec::new();
            chains
                .try_reserve_exact(batch)
                .map_err(|_| SwimmerError::OutOfMemory { what: "a batch of chains", bytes: batch as u128 * chain_bytes(n) })?;
            for b in 0..batch {
                chains.push(Chain::new(p, &g[b * (n - 1)..(b + 1) * (n - 1)], &arms[b * n..(b + 1) * n])?);
            }
            Ok::<_, SwimmerError>(chains)
        });
        Ok(Self { chains: chains.map_err(to_py)?, n })
    }

    /// Number of systems B.
    #[getter]
    fn batch(&self) -> usize {
        self.chains.len()
    }

    /// Swimmers per system N.
    #[getter]
    fn n_swimmers(&self) -> usize {
        self.n
    }

    /// Steps every system once. `actions`: int64 (B, N) codes 0 idle, 1 toggle arm 1,
    /// 2 toggle arm 2. Returns the centroid displacements (B, N) float64. All or nothing: on
    /// a bad action or a contact (ValueError, naming the first system that touched) no system
    /// of the batch moves.
    fn step<'py>(&mut self, py: Python<'py>, actions: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let (b, n) = (self.chains.len(), self.n);
        let acts = checked_actions(actions, b, n)?;
        let mut out = vec![0.0; b * n];
        let g = grain(self.chains[0].is_tabulated());
        // What every chain holds now, flat (B x N), to put back if any system fails.
        let rear: Vec<f64> = self.chains.iter().flat_map(|c| c.rear_positions().iter().copied()).collect();
        let arms: Vec<[bool; 2]> = self.chains.iter().flat_map(|c| (0..n).map(|k| c.arms(k))).collect();
        let result =
            py.detach(|| for_each_system(&mut self.chains, &acts, n, &mut out, n, g, |i, c, a, o| c.step(a, o).map_err(|e| (i, e))));
        if let Err((i, e)) = result {
            for ((c, r), a) in self.chains.iter_mut().zip(rear.chunks(n)).zip(arms.chunks(n)) {
                c.set_positions(r, a).expect("a state the chain held is valid");
            }
            return Err(PyValueError::new_err(format!("system {i}: {e}; no system moved")));
        }
        Ok(Array2::from_shape_vec((b, n), out).expect("shape").into_pyarray(py))
    }

    /// Sphere positions (B, N, 3, 3) float64: system, swimmer, sphere (rear to front), xyz.
    fn positions<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray4<f64>> {
        positions_of(py, self.chains.iter(), self.n)
    }

    /// Gaps (B, N-1) float64.
    fn gaps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        gaps_of(py, self.chains.iter(), self.n)
    }

    /// Centroids (B, N) float64.
    fn centroids<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        centroids_of(py, self.chains.iter(), self.n)
    }

    /// Arm states (B, N, 2) bool, True = extended.
    fn arms<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<bool>> {
        let n = self.n;
        let v: Vec<bool> = self.chains.iter().flat_map(|c| (0..n).flat_map(move |k| c.arms(k))).collect();
        Array3::from_shape_vec((self.chains.len(), n, 2), v).expect("shape").into_pyarray(py)
    }
}

/// Seeds of a batch: one (every system), or one per group of systems of equal size (the
/// systems of group g draw from seed g on streams 0, 1, ... within the group).
fn seeds_of(seed: &Bound<'_, PyAny>, batch: usize) -> PyResult<Vec<u64>> {
    let list: Vec<Bound<'_, PyAny>> = if seed.is_instance_of::<PyInt>() || seed.hasattr("__index__")? && !seed.hasattr("__len__")? {
        vec![seed.clone()]
    } else {
        seed.try_iter()
            .map_err(|_| PyValueError::new_err(format!("seed must be an integer or a list of integers, got {}", shown(seed))))?
            .collect::<PyResult<_>>()?
    };
    if list.is_empty() || !batch.is_multiple_of(list.len()) {
        return Err(PyValueError::new_err(format!(
            "{} seeds for a batch of {batch}: expected one seed, or one per group of systems (a divisor of the batch)",
            list.len()
        )));
    }
    list.iter().map(|s| count("seed", s, 0, u64::MAX)).collect()
}

/// A batch of `batch` independent episodes of the task (Eq. 4 of the paper).
///
/// `seed` is one integer (system `i` draws its random resets from ChaCha8 seeded with it on
/// stream `i`, so system 0 of any batch replays a batch of one with the same seed) or a list
/// of G integers for G equal groups of systems (system `j` of group `g` draws from seed `g` on
/// stream `j`: each group replays a batch of its own).
#[pyclass(module = "marl._kernel")]
struct TaskBatch {
    tasks: Vec<Task>,
    n: usize,
    /// Systems per seed group.
    group: usize,
    obs_dim: usize,
}

#[pymethods]
impl TaskBatch {
    #[new]
    #[pyo3(signature = (batch, n_swimmers=None, seed=None, **params))]
    fn new(
        py: Python<'_>,
        batch: &Bound<'_, PyAny>,
        n_swimmers: Option<&Bound<'_, PyAny>>,
        seed: Option<&Bound<'_, PyAny>>,
        params: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let batch = count("batch", batch, 1, 1 << 40)? as usize;
        let n = match n_swimmers {
            Some(v) => count("n_swimmers", v, 1, MAX_SWIMMERS as u64)? as usize,
            None => 2,
        };
        let seeds = match seed {
            Some(s) => seeds_of(s, batch)?,
            None => vec![0],
        };
        check_batch_memory(batch, n)?;
        let s = settings_from(params, true)?;
        warn_if_slow(py, n, s.swimmer.integrator == swimmers::Integrator::Rk4)?;
        let group = batch / seeds.len();
        let tasks = py.detach(|| {
            let mut tasks = Vec::new();
            tasks
                .try_reserve_exact(batch)
                .map_err(|_| SwimmerError::OutOfMemory { what: "a batch of tasks", bytes: batch as u128 * chain_bytes(n) })?;
            for i in 0..batch {
                tasks.push(Task::new(s.swimmer, s.task, n, seeds[i / group], (i % group) as u64)?);
            }
            Ok::<_, SwimmerError>(tasks)
        });
        Ok(Self { tasks: tasks.map_err(to_py)?, n, group, obs_dim: s.task.sensing.obs_dim() })
    }

    /// Number of systems B.
    #[getter]
    fn batch(&self) -> usize {
        self.tasks.len()
    }

    /// Swimmers per system N.
    #[getter]
    fn n_swimmers(&self) -> usize {
        self.n
    }

    /// Length of one swimmer's observation.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Random resets of the systems where `mask` (bool (B,)) is true, all if None. `seed`
    /// (one integer, or one per seed group) re-seeds each reset system on its stream;
    /// otherwise its generator continues.
    #[pyo3(signature = (mask=None, seed=None))]
    fn reset(&mut self, py: Python<'_>, mask: Option<numpy::PyReadonlyArray1<'_, bool>>, seed: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let b = self.tasks.len();
        let mask: Vec<bool> = match mask {
            Some(m) if m.len() != b => return Err(PyValueError::new_err(format!("mask must have shape ({b},), got {:?}", m.shape()))),
            Some(m) => m.as_array().to_vec(),
            None => vec![true; b],
        };
        let seeds = match seed {
            Some(s) => Some(self.group_seeds(s)?),
            None => None,
        };
        let group = self.group;
        let mut unused = vec![0u8; b];
        py.detach(|| {
            // A reset draws and places the spheres: cheap, like a tabulated step.
            for_each_system(&mut self.tasks, &mask, 1, &mut unused, 1, grain(true), |i, t, m, _| {
                if m[0] {
                    t.reset(seeds.as_ref().map(|s| s[i / group]), None, None)?;
                }
                Ok(())
            })
        })
        .map_err(to_py)
    }

    /// Resets system `index` from explicit initial conditions: `gaps` (N-1 floats) and/or
    /// `extended` (N pairs of bools); what is not given is drawn at random.
    #[pyo3(signature = (index, seed=None, gaps=None, extended=None))]
    fn reset_one(
        &mut self,
        index: &Bound<'_, PyAny>,
        seed: Option<&Bound<'_, PyAny>>,
        gaps: Option<Vec<f64>>,
        extended: Option<Vec<[bool; 2]>>,
    ) -> PyResult<()> {
        let b = self.tasks.len();
        let index = count("index", index, 0, b as u64 - 1)? as usize;
        let seed = seed.map(|s| count("seed", s, 0, u64::MAX)).transpose()?;
        self.tasks[index].reset(seed, gaps.as_deref(), extended.as_deref()).map_err(to_py)
    }

    /// Steps every system. `actions` int64 (B, N) codes. Returns a `StepResult` with the
    /// reward, flags, the observations after the step and the displacements. All or nothing:
    /// on any error no system moves.
    fn step<'py>(&mut self, py: Python<'py>, actions: &Bound<'py, PyAny>) -> PyResult<StepResult> {
        let acts = checked_actions(actions, self.tasks.len(), self.n)?;
        self.step_codes(py, acts)
    }

    /// Steps every system by joint actions (B,) int64 (`decode_joint`'s order), as `step`.
    fn step_joint<'py>(&mut self, py: Python<'py>, actions: &Bound<'py, PyAny>) -> PyResult<StepResult> {
        let (b, n) = (self.tasks.len(), self.n);
        let joint_actions = read_i64("joint actions", actions, &[b])?;
        let mut acts = vec![0i64; b * n];
        for (i, (&j, codes)) in joint_actions.iter().zip(acts.chunks_mut(n)).enumerate() {
            joint::decode(j, codes).map_err(|e| PyValueError::new_err(format!("system {i}: {e}")))?;
        }
        self.step_codes(py, acts)
    }

    /// (per-swimmer observations float32 (B, N, obs_dim), joint state float32 (B, 3N-1)).
    fn observe<'py>(&self, py: Python<'py>) -> (Bound<'py, PyArray3<f32>>, Bound<'py, PyArray2<f32>>) {
        let (b, n) = (self.tasks.len(), self.n);
        let (obs, state) = self.observe_vecs();
        (
            Array3::from_shape_vec((b, n, self.obs_dim), obs).expect("shape").into_pyarray(py),
            Array2::from_shape_vec((b, state_dim(n)), state).expect("shape").into_pyarray(py),
        )
    }

    /// Centroid displacement of each swimmer over the last step (B, N) float64.
    fn displacement<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let v: Vec<f64> = self.tasks.iter().flat_map(|t| t.displacement().iter().copied()).collect();
        Array2::from_shape_vec((self.tasks.len(), self.n), v).expect("shape").into_pyarray(py)
    }

    /// Centroids (B, N) float64.
    fn centroids<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        centroids_of(py, self.tasks.iter().map(Task::chain), self.n)
    }

    /// Gaps (B, N-1) float64.
    fn gaps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        gaps_of(py, self.tasks.iter().map(Task::chain), self.n)
    }

    /// Sphere positions (B, N, 3, 3) float64.
    fn positions<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray4<f64>> {
        positions_of(py, self.tasks.iter().map(Task::chain), self.n)
    }

    /// Everything that decides the future of every system, as a dict of numpy arrays (for
    /// checkpoints): rear (B, N), extended (B, N, 2), displacement (B, N), steps (B,),
    /// over (B,), rng_seed (B, 32) uint8, rng_stream (B,), rng_word_pos (B, 2) uint64 (low,
    /// high).
    fn get_state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (b, n) = (self.tasks.len(), self.n);
        let snaps: Vec<TaskSnapshot> = self.tasks.iter().map(|t| t.snapshot()).collect();
        let d = PyDict::new(py);
        let flat = |f: &dyn Fn(&TaskSnapshot) -> Vec<f64>| snaps.iter().flat_map(f).collect::<Vec<f64>>();
        d.set_item("rear", Array2::from_shape_vec((b, n), flat(&|s| s.rear.clone())).expect("shape").into_pyarray(py))?;
        d.set_item("displacement", Array2::from_shape_vec((b, n), flat(&|s| s.displacement.clone())).expect("shape").into_pyarray(py))?;
        let ext: Vec<bool> = snaps.iter().flat_map(|s| s.extended.iter().flatten().copied()).collect();
        d.set_item("extended", Array3::from_shape_vec((b, n, 2), ext).expect("shape").into_pyarray(py))?;
        d.set_item("steps", snaps.iter().map(|s| s.steps).collect::<Array1<u64>>().into_pyarray(py))?;
        d.set_item("over", snaps.iter().map(|s| s.over).collect::<Array1<bool>>().into_pyarray(py))?;
        let seed: Vec<u8> = snaps.iter().flat_map(|s| s.rng_seed).collect();
        d.set_item("rng_seed", Array2::from_shape_vec((b, 32), seed).expect("shape").into_pyarray(py))?;
        d.set_item("rng_stream", snaps.iter().map(|s| s.rng_stream).collect::<Array1<u64>>().into_pyarray(py))?;
        let pos: Vec<u64> = snaps.iter().flat_map(|s| [s.rng_word_pos as u64, (s.rng_word_pos >> 64) as u64]).collect();
        d.set_item("rng_word_pos", Array2::from_shape_vec((b, 2), pos).expect("shape").into_pyarray(py))?;
        Ok(d)
    }

    /// Restores what `get_state` returned (same batch size and swimmer count). All or
    /// nothing: a state this batch could not have reached (wrong shapes or dtypes, non-finite
    /// or far-away positions, a step count past max_steps) is a ValueError and changes nothing.
    fn set_state(&mut self, state: &Bound<'_, PyAny>) -> PyResult<()> {
        let (b, n) = (self.tasks.len(), self.n);
        let state = state
            .cast::<PyDict>()
            .map_err(|_| PyValueError::new_err(format!("state must be the dict get_state returned, got {}", shown(state))))?;
        fn get<'py, T: for<'a> FromPyObject<'a, 'py>>(state: &Bound<'py, PyDict>, k: &str, dtype: &str) -> PyResult<T> {
            let v = state.get_item(k)?.ok_or_else(|| PyValueError::new_err(format!("state is missing {k:?}")))?;
            v.extract()
                .map_err(|_| PyValueError::new_err(format!("state[{k:?}] must be a numpy array of dtype {dtype}, got {}", shown(&v))))
        }
        let rear: PyReadonlyArray2<f64> = get(state, "rear", "float64")?;
        let disp: PyReadonlyArray2<f64> = get(state, "displacement", "float64")?;
        let ext: numpy::PyReadonlyArray3<bool> = get(state, "extended", "bool")?;
        let steps: numpy::PyReadonlyArray1<u64> = get(state, "steps", "uint64")?;
        let over: numpy::PyReadonlyArray1<bool> = get(state, "over", "bool")?;
        let seed: PyReadonlyArray2<u8> = get(state, "rng_seed", "uint8")?;
        let stream: numpy::PyReadonlyArray1<u64> = get(state, "rng_stream", "uint64")?;
        let pos: PyReadonlyArray2<u64> = get(state, "rng_word_pos", "uint64")?;
        let shapes: [(&str, &[usize], Vec<usize>); 8] = [
            ("rear", rear.shape(), vec![b, n]),
            ("displacement", disp.shape(), vec![b, n]),
            ("extended", ext.shape(), vec![b, n, 2]),
            ("steps", steps.shape(), vec![b]),
            ("over", over.shape(), vec![b]),
            ("rng_seed", seed.shape(), vec![b, 32]),
            ("rng_stream", stream.shape(), vec![b]),
            ("rng_word_pos", pos.shape(), vec![b, 2]),
        ];
        for (name, got, expected) in shapes {
            if got != expected.as_slice() {
                return Err(PyValueError::new_err(format!(
                    "state[{name:?}] has shape {got:?}, expected {expected:?} for a batch of {b} systems of {n} swimmers"
                )));
            }
        }
        let (rear, disp, ext, steps, over, seed, stream, pos) = (
            rear.as_array(),
            disp.as_array(),
            ext.as_array(),
            steps.as_array(),
            over.as_array(),
            seed.as_array(),
            stream.as_array(),
            pos.as_array(),
        );
        // All or nothing: restore into copies, keep them only if every system restored.
        let mut restored = self.tasks.clone();
        for (i, t) in restored.iter_mut().enumerate() {
            let mut rng_seed = [0u8; 32];
            rng_seed.iter_mut().zip(seed.row(i)).for_each(|(d, s)| *d = *s);
            let snap = TaskSnapshot {
                rear: rear.row(i).to_vec(),
                extended: (0..n).map(|k| [ext[[i, k, 0]], ext[[i, k, 1]]]).collect(),
                displacement: disp.row(i).to_vec(),
                steps: steps[i],
                over: over[i],
                rng_seed,
                rng_stream: stream[i],
                rng_word_pos: pos[[i, 0]] as u128 | ((pos[[i, 1]] as u128) << 64),
            };
            t.restore(&snap).map_err(|e| PyValueError::new_err(format!("system {i}: {e}; nothing was restored")))?;
        }
        self.tasks = restored;
        Ok(())
    }

    /// Steps taken in each system's episode (B,) uint64.
    fn steps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u64>> {
        self.tasks.iter().map(|t| t.steps()).collect::<Array1<u64>>().into_pyarray(py)
    }
}

impl TaskBatch {
    fn group_seeds(&self, seed: &Bound<'_, PyAny>) -> PyResult<Vec<u64>> {
        let seeds = seeds_of(seed, self.tasks.len())?;
        match seeds.len() {
            1 => Ok(vec![seeds[0]; self.tasks.len() / self.group]),
            g if g * self.group == self.tasks.len() => Ok(seeds),
            g => Err(PyValueError::new_err(format!(
                "{g} seeds for {} seed groups: expected one, or one per group",
                self.tasks.len() / self.group
            ))),
        }
    }

    fn observe_vecs(&self) -> (Vec<f32>, Vec<f32>) {
        let n = self.n;
        let (da, ds) = (n * self.obs_dim, state_dim(n));
        let mut obs = vec![0f32; self.tasks.len() * da];
        let mut state = vec![0f32; self.tasks.len() * ds];
        for ((t, o), s) in self.tasks.iter().zip(obs.chunks_mut(da)).zip(state.chunks_mut(ds)) {
            t.observe(o, s);
        }
        (obs, state)
    }

    /// Steps every system by checked action codes (B x N, flat): all or nothing.
    fn step_codes(&mut self, py: Python<'_>, acts: Vec<i64>) -> PyResult<StepResult> {
        let (b, n) = (self.tasks.len(), self.n);
        if let Some(i) = self.tasks.iter().position(|t| t.is_over()) {
            return Err(PyRuntimeError::new_err(format!("system {i}: {}", SwimmerError::EpisodeOver)));
        }
        // What every system holds now, to put back if any fails (a step of one system is
        // atomic already; the others must not have moved either).
        let (mut rear, mut arms, mut disp) = (vec![0.0; b * n], vec![[false; 2]; b * n], vec![0.0; b * n]);
        let mut counts = Vec::with_capacity(b);
        for (i, t) in self.tasks.iter().enumerate() {
            let r = i * n..(i + 1) * n;
            counts.push(t.save_motion(&mut rear[r.clone()], &mut arms[r.clone()], &mut disp[r]));
        }
        let mut outcomes = vec![Outcome::default(); b];
        let g = grain(self.tasks[0].chain().is_tabulated());
        let result = py.detach(|| {
            for_each_system(&mut self.tasks, &acts, n, &mut outcomes, 1, g, |i, t, a, o| {
                o[0] = t.step(a).map_err(|e| (i, e))?;
                Ok(())
            })
        });
        if let Err((i, e)) = result {
            for (k, (t, &(steps, over))) in self.tasks.iter_mut().zip(&counts).enumerate() {
                let r = k * n..(k + 1) * n;
                t.restore_motion(&rear[r.clone()], &arms[r.clone()], &disp[r], steps, over).expect("a state the task held is valid");
            }
            return Err(PyValueError::new_err(format!("system {i}: {e}; no system moved")));
        }
        let (obs, state) = self.observe_vecs();
        let reward: Array1<f64> = outcomes.iter().map(|o| o.reward).collect();
        let flags = |f: fn(&Outcome) -> bool| outcomes.iter().map(f).collect::<Array1<bool>>().into_pyarray(py).unbind();
        Ok(StepResult {
            reward: reward.into_pyarray(py).unbind(),
            terminated: flags(|o| o.terminated),
            truncated: flags(|o| o.truncated),
            collided: flags(|o| o.collided),
            observation: Array3::from_shape_vec((b, n, self.obs_dim), obs).expect("shape").into_pyarray(py).unbind(),
            state: Array2::from_shape_vec((b, state_dim(n)), state).expect("shape").into_pyarray(py).unbind(),
            displacement: self.displacement(py).unbind(),
        })
    }
}

/// What `TaskBatch.step` returns: arrays over the batch.
#[pyclass(module = "marl._kernel", get_all, frozen)]
struct StepResult {
    /// Team reward (B,) float64.
    reward: Py<PyArray1<f64>>,
    /// (B,) bool.
    terminated: Py<PyArray1<bool>>,
    /// (B,) bool.
    truncated: Py<PyArray1<bool>>,
    /// Spheres touched: the step was refused and counted as a collision, (B,) bool.
    collided: Py<PyArray1<bool>>,
    /// Per-swimmer observations after the step (B, N, obs_dim) float32.
    observation: Py<PyArray3<f32>>,
    /// Joint state after the step (B, 3N-1) float32.
    state: Py<PyArray2<f32>>,
    /// Centroid displacements over the step (B, N) float64.
    displacement: Py<PyArray2<f64>>,
}

/// The `marl._kernel` module: `Swimmers`, `TaskBatch`, `StepResult`, `defaults()`, `check_settings`,
/// `observation_fields()`, `state_dim(n)`, `decode_joint`, `encode_joint` and the limits
/// `MAX_SWIMMERS`, `MAX_COLLOCATED_SWIMMERS`, `MAX_JOINT_SWIMMERS`.
#[pymodule]
fn _kernel(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Swimmers>()?;
    m.add_class::<TaskBatch>()?;
    m.add_class::<StepResult>()?;
    m.add("MAX_SWIMMERS", MAX_SWIMMERS)?;
    m.add("MAX_COLLOCATED_SWIMMERS", MAX_COLLOCATED_SWIMMERS)?;
    m.add("MAX_JOINT_SWIMMERS", joint::MAX_JOINT_SWIMMERS)?;
    m.add_function(wrap_pyfunction!(defaults, m)?)?;
    m.add_function(wrap_pyfunction!(check_settings, m)?)?;
    m.add_function(wrap_pyfunction!(py_state_dim, m)?)?;
    m.add_function(wrap_pyfunction!(observation_fields, m)?)?;
    m.add_function(wrap_pyfunction!(decode_joint, m)?)?;
    m.add_function(wrap_pyfunction!(encode_joint, m)?)?;
    Ok(())
}
