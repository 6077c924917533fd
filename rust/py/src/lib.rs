//! `marl._kernel`: the thin Python binding of the `swimmers` core.
//!
//! Converts and checks numpy inputs, runs the core with the GIL released, maps the core's
//! errors to `ValueError` (`RuntimeError` for stepping a finished episode). Nothing else.

use numpy::ndarray::{Array1, Array2, Array3, Array4, ArrayView2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyArray4, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use swimmers::batch::{for_each_system, grain};
use swimmers::{state_dim, Chain, Integrator, Mobility, Outcome, SwimmerError, SwimmerParams, Task, TaskParams, TaskSnapshot, AGENT_OBS_DIM};

fn to_py(e: SwimmerError) -> PyErr {
    match e {
        SwimmerError::EpisodeOver(_) => PyRuntimeError::new_err(e.to_string()),
        _ => PyValueError::new_err(e.to_string()),
    }
}

/// Reads one keyword argument, naming it and the value on a wrong type.
fn arg<'a, 'py, T: FromPyObject<'a, 'py>>(name: &str, value: &'a Bound<'py, PyAny>, expected: &str) -> PyResult<T> {
    value.extract().map_err(|_| PyValueError::new_err(format!("{name} must be {expected}, got {value}")))
}

/// Physics (and, for a task, task) parameters from keyword arguments named as the core's
/// fields; what is not given keeps the core's default (`SwimmerParams::default()`,
/// `TaskParams::default()`: the one place the defaults are written). Validated.
fn params_from(kwargs: Option<&Bound<'_, PyDict>>, task: bool) -> PyResult<(SwimmerParams, TaskParams)> {
    let (mut s, mut t) = (SwimmerParams::default(), TaskParams::default());
    if let Some(kw) = kwargs {
        for (key, v) in kw.iter() {
            let name: String = key.extract()?;
            let (num, int, flag, text) = ("a number", "a non-negative integer", "True or False", "a string");
            match name.as_str() {
                "radius" => s.radius = arg(&name, &v, num)?,
                "arm_extended" => s.arm_extended = arg(&name, &v, num)?,
                "arm_contracted" => s.arm_contracted = arg(&name, &v, num)?,
                "viscosity" => s.viscosity = arg(&name, &v, num)?,
                "mobility" => s.mobility = Mobility::from_name(&arg::<String>(&name, &v, text)?).map_err(to_py)?,
                "integrator" => s.integrator = Integrator::from_name(&arg::<String>(&name, &v, text)?).map_err(to_py)?,
                "substeps" => s.substeps = arg(&name, &v, int)?,
                "tabulate" => s.tabulate = arg(&name, &v, flag)?,
                "d_lower" if task => t.d_lower = arg(&name, &v, num)?,
                "d_soft" if task => t.d_soft = arg(&name, &v, num)?,
                "d_upper" if task => t.d_upper = arg(&name, &v, num)?,
                "r_soft" if task => t.r_soft = arg(&name, &v, num)?,
                "r_terminate" if task => t.r_terminate = arg(&name, &v, num)?,
                "max_steps" if task => t.max_steps = arg(&name, &v, int)?,
                "reset_gap_low" if task => t.reset_gap_low = arg(&name, &v, num)?,
                "reset_gap_high" if task => t.reset_gap_high = arg(&name, &v, num)?,
                other => {
                    let py = kw.py();
                    let known: Vec<String> = param_dict(py, &s, &t, task)?.keys().iter().map(|k| k.to_string()).collect();
                    return Err(PyValueError::new_err(format!("unknown setting {other:?}: expected one of {known:?}")));
                }
            }
        }
    }
    s.validate().map_err(to_py)?;
    if task {
        t.validate().map_err(to_py)?;
    }
    Ok((s, t))
}

/// The parameters by their Python names (the task's too when `task`).
fn param_dict<'py>(py: Python<'py>, s: &SwimmerParams, t: &TaskParams, task: bool) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("radius", s.radius)?;
    d.set_item("arm_extended", s.arm_extended)?;
    d.set_item("arm_contracted", s.arm_contracted)?;
    d.set_item("viscosity", s.viscosity)?;
    d.set_item("mobility", s.mobility.name())?;
    d.set_item("integrator", s.integrator.name())?;
    d.set_item("substeps", s.substeps)?;
    d.set_item("tabulate", s.tabulate)?;
    if task {
        d.set_item("d_lower", t.d_lower)?;
        d.set_item("d_soft", t.d_soft)?;
        d.set_item("d_upper", t.d_upper)?;
        d.set_item("r_soft", t.r_soft)?;
        d.set_item("r_terminate", t.r_terminate)?;
        d.set_item("max_steps", t.max_steps)?;
        d.set_item("reset_gap_low", t.reset_gap_low)?;
        d.set_item("reset_gap_high", t.reset_gap_high)?;
    }
    Ok(d)
}

/// The core's defaults of every physics and task parameter, by the keyword names that
/// `TaskBatch` and `Swimmers` take (`marl.config.SwimmerConfig` is tested against it).
#[pyfunction]
fn defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    param_dict(py, &SwimmerParams::default(), &TaskParams::default(), true)
}

/// Length of the joint state of `n` swimmers: 2N arm states, then N - 1 gaps.
#[pyfunction(name = "state_dim")]
fn py_state_dim(n: usize) -> usize {
    state_dim(n)
}

/// Largest memory a batch may ask for; above it the constructor refuses with the figure.
const MAX_BATCH_BYTES: u128 = 16 << 30;

/// Refuses a batch whose chains would need more than `MAX_BATCH_BYTES` (each chain keeps a
/// 3N x 3N mobility matrix and a 2N x 2N tension system).
fn check_batch_memory(batch: usize, n: usize) -> PyResult<()> {
    let (b, n) = (batch as u128, n as u128);
    let per_system = n.saturating_mul(n).saturating_mul(13).saturating_add(40 * n).saturating_mul(8).saturating_add(512);
    let bytes = b.saturating_mul(per_system);
    if bytes > MAX_BATCH_BYTES {
        return Err(PyValueError::new_err(format!(
            "a batch of {batch} systems of {n} swimmers would need about {:.1} GiB; expected at most {} GiB (fewer systems or swimmers)",
            bytes as f64 / (1u64 << 30) as f64,
            MAX_BATCH_BYTES >> 30
        )));
    }
    Ok(())
}

/// Reads an int64 action array of shape (batch, n) into a flat vector.
fn read_actions(actions: &Bound<'_, PyAny>, batch: usize, n: usize) -> PyResult<Vec<i64>> {
    let arr: PyReadonlyArray2<i64> = actions.extract().map_err(|_| {
        let desc = match actions.getattr("dtype") {
            Ok(d) => format!("an array of dtype {d} and shape {}", actions.getattr("shape").map(|s| s.to_string()).unwrap_or_default()),
            Err(_) => format!("{}", actions.get_type().name().map(|s| s.to_string()).unwrap_or_default()),
        };
        PyValueError::new_err(format!("actions must be an int64 numpy array of shape ({batch}, {n}), got {desc}"))
    })?;
    if arr.shape() != [batch, n] {
        return Err(PyValueError::new_err(format!(
            "actions must have shape ({batch}, {n}), got {:?}",
            arr.shape()
        )));
    }
    Ok(arr.as_array().iter().copied().collect())
}

fn read_gaps(gaps: ArrayView2<'_, f64>, batch: usize, n: usize) -> PyResult<Vec<f64>> {
    if gaps.shape() != [batch, n - 1] {
        return Err(PyValueError::new_err(format!(
            "gaps must have shape ({batch}, {}), got {:?}",
            n - 1,
            gaps.shape()
        )));
    }
    Ok(gaps.iter().copied().collect())
}

/// Reads and checks the action codes of a batch (nothing moves on a bad one).
fn checked_actions(actions: &Bound<'_, PyAny>, batch: usize, n: usize) -> PyResult<Vec<i64>> {
    let acts = read_actions(actions, batch, n)?;
    for (i, a) in acts.iter().enumerate() {
        swimmers::check_action(i % n, *a).map_err(to_py)?;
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
        let (p, _) = params_from(params, false)?;
        let ext = extended.as_array();
        let (batch, n) = (ext.shape()[0], ext.shape()[1]);
        if ext.shape()[2] != 2 || n == 0 || batch == 0 {
            return Err(PyValueError::new_err(format!(
                "extended must have shape (batch >= 1, n_swimmers >= 1, 2), got {:?}",
                ext.shape()
            )));
        }
        check_batch_memory(batch, n)?;
        let g = read_gaps(gaps.as_array(), batch, n)?;
        let arms: Vec<[bool; 2]> = ext.outer_iter().flat_map(|s| s.outer_iter().map(|a| [a[0], a[1]]).collect::<Vec<_>>()).collect();
        let chains = py.detach(|| {
            (0..batch)
                .map(|b| Chain::new(p, &g[b * (n - 1)..(b + 1) * (n - 1)], &arms[b * n..(b + 1) * n]))
                .collect::<Result<Vec<_>, _>>()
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
        let result = py.detach(|| {
            for_each_system(&mut self.chains, &acts, n, &mut out, n, g, |i, c, a, o| {
                c.step(a, o).map_err(|e| (i, e))
            })
        });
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

/// A batch of `batch` independent episodes of the task (Eq. 4 of the paper).
///
/// System `i` draws its random resets from ChaCha8 seeded with `seed` on stream `i`, so system
/// 0 of any batch replays a batch of one with the same seed.
#[pyclass(module = "marl._kernel")]
struct TaskBatch {
    tasks: Vec<Task>,
    n: usize,
}

#[pymethods]
impl TaskBatch {
    #[new]
    #[pyo3(signature = (batch, n_swimmers=2, seed=0, **params))]
    fn new(py: Python<'_>, batch: usize, n_swimmers: usize, seed: u64, params: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        if batch == 0 {
            return Err(PyValueError::new_err("batch must be >= 1, got 0"));
        }
        if n_swimmers == 0 {
            return Err(to_py(SwimmerError::NoSwimmers(0)));
        }
        check_batch_memory(batch, n_swimmers)?;
        let (p, t) = params_from(params, true)?;
        let tasks = py.detach(|| {
            (0..batch).map(|i| Task::new(p, t, n_swimmers, seed, i as u64)).collect::<Result<Vec<_>, _>>()
        });
        Ok(Self { tasks: tasks.map_err(to_py)?, n: n_swimmers })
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

    /// Random resets of the systems where `mask` (bool (B,)) is true, all if None. `seed`
    /// re-seeds each reset system (stream = its index); otherwise its generator continues.
    #[pyo3(signature = (mask=None, seed=None))]
    fn reset(&mut self, py: Python<'_>, mask: Option<numpy::PyReadonlyArray1<'_, bool>>, seed: Option<u64>) -> PyResult<()> {
        let b = self.tasks.len();
        let mask: Vec<bool> = match mask {
            Some(m) if m.len() != b => {
                return Err(PyValueError::new_err(format!("mask must have shape ({b},), got {:?}", m.shape())))
            }
            Some(m) => m.as_array().to_vec(),
            None => vec![true; b],
        };
        let mut unused = vec![0u8; b];
        py.detach(|| {
            // A reset draws and places the spheres: cheap, like a tabulated step.
            for_each_system(&mut self.tasks, &mask, 1, &mut unused, 1, grain(true), |_, t, m, _| {
                if m[0] {
                    t.reset(seed, None, None)?;
                }
                Ok(())
            })
        })
        .map_err(to_py)
    }

    /// Resets system `index` from explicit initial conditions: `gaps` (N-1 floats) and/or
    /// `extended` (N pairs of bools); what is not given is drawn at random.
    #[pyo3(signature = (index, seed=None, gaps=None, extended=None))]
    fn reset_one(&mut self, index: usize, seed: Option<u64>, gaps: Option<Vec<f64>>, extended: Option<Vec<[bool; 2]>>) -> PyResult<()> {
        let b = self.tasks.len();
        let task = self
            .tasks
            .get_mut(index)
            .ok_or_else(|| PyValueError::new_err(format!("index {index} out of range for a batch of {b}")))?;
        task.reset(seed, gaps.as_deref(), extended.as_deref()).map_err(to_py)
    }

    /// Steps every system. `actions` int64 (B, N). Returns a `StepResult` with the reward,
    /// flags, the observations after the step and the displacements. Nothing moves on error.
    fn step<'py>(&mut self, py: Python<'py>, actions: &Bound<'py, PyAny>) -> PyResult<StepResult> {
        let (b, n) = (self.tasks.len(), self.n);
        let acts = checked_actions(actions, b, n)?;
        if let Some(i) = self.tasks.iter().position(|t| t.is_over()) {
            return Err(to_py(SwimmerError::EpisodeOver(i)));
        }
        let ds = state_dim(n);
        let mut outcomes = vec![Outcome::default(); b];
        let g = grain(self.tasks[0].chain().is_tabulated());
        py.detach(|| {
            for_each_system(&mut self.tasks, &acts, n, &mut outcomes, 1, g, |_, t, a, o| {
                o[0] = t.step(a)?;
                Ok(())
            })
        })
        .map_err(to_py)?;
        let (obs, state) = self.observe_vecs();
        let reward: Array1<f64> = outcomes.iter().map(|o| o.reward).collect();
        let flags = |f: fn(&Outcome) -> bool| outcomes.iter().map(f).collect::<Array1<bool>>().into_pyarray(py).unbind();
        Ok(StepResult {
            reward: reward.into_pyarray(py).unbind(),
            terminated: flags(|o| o.terminated),
            truncated: flags(|o| o.truncated),
            collided: flags(|o| o.collided),
            observation: Array3::from_shape_vec((b, n, AGENT_OBS_DIM), obs).expect("shape").into_pyarray(py).unbind(),
            state: Array2::from_shape_vec((b, ds), state).expect("shape").into_pyarray(py).unbind(),
            displacement: self.displacement(py).unbind(),
        })
    }

    /// (per-swimmer observations float32 (B, N, 4), joint state float32 (B, 3N-1)).
    fn observe<'py>(&self, py: Python<'py>) -> (Bound<'py, PyArray3<f32>>, Bound<'py, PyArray2<f32>>) {
        let (b, n) = (self.tasks.len(), self.n);
        let (obs, state) = self.observe_vecs();
        (
            Array3::from_shape_vec((b, n, AGENT_OBS_DIM), obs).expect("shape").into_pyarray(py),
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
    fn get_state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let (b, n) = (self.tasks.len(), self.n);
        let snaps: Vec<TaskSnapshot> = self.tasks.iter().map(|t| t.snapshot()).collect();
        let d = pyo3::types::PyDict::new(py);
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

    /// Restores what `get_state` returned (same batch size and swimmer count).
    fn set_state(&mut self, state: &Bound<'_, pyo3::types::PyDict>) -> PyResult<()> {
        let (b, n) = (self.tasks.len(), self.n);
        let get = |k: &str| -> PyResult<Bound<'_, PyAny>> {
            state.get_item(k)?.ok_or_else(|| PyValueError::new_err(format!("state is missing {k:?}")))
        };
        let rear: PyReadonlyArray2<f64> = get("rear")?.extract()?;
        let disp: PyReadonlyArray2<f64> = get("displacement")?.extract()?;
        let ext: numpy::PyReadonlyArray3<bool> = get("extended")?.extract()?;
        let steps: numpy::PyReadonlyArray1<u64> = get("steps")?.extract()?;
        let over: numpy::PyReadonlyArray1<bool> = get("over")?.extract()?;
        let seed: PyReadonlyArray2<u8> = get("rng_seed")?.extract()?;
        let stream: numpy::PyReadonlyArray1<u64> = get("rng_stream")?.extract()?;
        let pos: PyReadonlyArray2<u64> = get("rng_word_pos")?.extract()?;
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
        let (rear, disp, ext, steps, over, seed, stream, pos) =
            (rear.as_array(), disp.as_array(), ext.as_array(), steps.as_array(), over.as_array(), seed.as_array(), stream.as_array(), pos.as_array());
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
    fn observe_vecs(&self) -> (Vec<f32>, Vec<f32>) {
        let n = self.n;
        let (da, ds) = (n * AGENT_OBS_DIM, state_dim(n));
        let mut obs = vec![0f32; self.tasks.len() * da];
        let mut state = vec![0f32; self.tasks.len() * ds];
        for ((t, o), s) in self.tasks.iter().zip(obs.chunks_mut(da)).zip(state.chunks_mut(ds)) {
            t.observe(o, s);
        }
        (obs, state)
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
    /// Per-swimmer observations after the step (B, N, 4) float32.
    observation: Py<PyArray3<f32>>,
    /// Joint state after the step (B, 3N-1) float32.
    state: Py<PyArray2<f32>>,
    /// Centroid displacements over the step (B, N) float64.
    displacement: Py<PyArray2<f64>>,
}

/// The `marl._kernel` module: `Swimmers`, `TaskBatch`, `StepResult`, `AGENT_OBS_DIM`,
/// `defaults()`, `state_dim(n)`.
#[pymodule]
fn _kernel(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Swimmers>()?;
    m.add_class::<TaskBatch>()?;
    m.add_class::<StepResult>()?;
    m.add("AGENT_OBS_DIM", AGENT_OBS_DIM)?;
    m.add_function(wrap_pyfunction!(defaults, m)?)?;
    m.add_function(wrap_pyfunction!(py_state_dim, m)?)?;
    Ok(())
}
