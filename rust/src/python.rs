//! The `hapg._core` extension module: thin PyO3 bindings over [`crate::batch`].
//!
//! Each binding borrows its float arrays without copying where they are C-contiguous, checks
//! dtypes here and everything else in the core, runs batched math with the GIL released, and
//! returns new numpy arrays. Every [`Error`] becomes a `ValueError` that names the argument.
//! One observation keeps the GIL (releasing it costs more than the forward pass), and so do
//! `sample` and the sampler's steppers (`GaussianStepper`, `CategoricalStepper`), which draw
//! from a numpy `Generator` while holding its lock.

use crate::batch::{
    check_continuous_actions, check_discrete_actions, CategoricalPolicy, GaussianPolicy, Params,
};
use crate::error::Error;
use crate::importance::Weighting;
use crate::policy::Head;
use numpy::ndarray::Array2;
use numpy::npyffi::random::bitgen_t;
use numpy::{
    Element, IntoPyArray, PyArray1, PyArray2, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods,
};
use pyo3::create_exception;
use pyo3::exceptions::{PyMemoryError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::intern;
use pyo3::prelude::*;
use pyo3::types::{PyCapsule, PyTuple};
use std::borrow::Cow;
use std::time::Instant;

// Named by its full path, so that the class can be found again when an exception is unpickled
// (in another process, say).
create_exception!(
    hapg._core,
    NonFiniteObservation,
    PyValueError,
    "The env returned an observation with NaN or an infinity in it."
);

/// See the comment on `mimalloc` in Cargo.toml.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

impl From<Error> for PyErr {
    fn from(err: Error) -> PyErr {
        PyValueError::new_err(err.to_string())
    }
}

/// A numpy array argument read as a flat C-order slice, with its shape.
struct ArrayArg<'a, T: Clone> {
    data: Cow<'a, [T]>,
    shape: Vec<usize>,
}

/// Reads `obj` as an array of `T`, naming `arg` and `dtype_name` if it is not one.
fn array_arg<'py, T: Element + Copy>(
    arg: &str,
    dtype_name: &str,
    obj: &Bound<'py, PyAny>,
) -> PyResult<(Bound<'py, PyArrayDyn<T>>, Vec<usize>)> {
    let array = obj.cast::<PyArrayDyn<T>>().map_err(|_| {
        let got = match obj.getattr("dtype") {
            Ok(dtype) => format!("an array of dtype {dtype}"),
            Err(_) => format!("a {}", type_name(obj)),
        };
        PyValueError::new_err(format!(
            "{arg}: expected a numpy array of dtype {dtype_name}, got {got}"
        ))
    })?;
    let shape = array.shape().to_vec();
    Ok((array.clone(), shape))
}

/// A shared borrow of `array`, or a ValueError if Rust code elsewhere holds it mutably.
fn readonly<'py, T: Element>(
    arg: &str,
    array: &Bound<'py, PyArrayDyn<T>>,
) -> PyResult<numpy::PyReadonlyArrayDyn<'py, T>> {
    array
        .try_readonly()
        .map_err(|_| PyValueError::new_err(format!("{arg}: the array is being written elsewhere")))
}

/// Borrows the data of `array` (the argument `arg`) in C order, copying only if it is not
/// C-contiguous (a MemoryError, not an abort, if the copy does not fit: a broadcast view can
/// be far larger than the memory behind it).
fn c_order<'a, T: Element + Copy>(
    arg: &str,
    array: &'a numpy::PyReadonlyArrayDyn<'_, T>,
) -> PyResult<Cow<'a, [T]>> {
    match array.as_slice() {
        Ok(slice) if array.is_c_contiguous() => Ok(Cow::Borrowed(slice)),
        _ => {
            let view = array.as_array();
            let mut copy = allocated::<T>(view.len(), arg, "a C-order copy")?;
            copy.extend(view.iter().copied());
            Ok(Cow::Owned(copy))
        }
    }
}

/// An empty vector with room for `n` values, or a MemoryError naming `arg` and what the room
/// was for.
fn allocated<T>(n: usize, arg: &str, what: &str) -> PyResult<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(n)
        .map_err(|_| PyMemoryError::new_err(format!("{arg}: no memory for {what} ({n} values)")))?;
    Ok(v)
}

/// `n` zeros for the argument `arg`, or a MemoryError.
fn zeros(n: usize, arg: &str) -> PyResult<Vec<f64>> {
    let mut v = allocated(n, arg, "its values")?;
    v.resize(n, 0.0);
    Ok(v)
}

/// The trajectory lengths argument: a 1-d int64 array, copied out.
fn lengths_arg(lengths: &Bound<'_, PyAny>) -> PyResult<Vec<i64>> {
    int64_vector_arg("lengths", lengths)
}

/// A real-number argument (a Python float or int, or a numpy scalar), named `arg` if it is not.
fn number_arg(arg: &str, obj: &Bound<'_, PyAny>) -> PyResult<f64> {
    obj.extract::<f64>().map_err(|_| {
        PyValueError::new_err(format!(
            "{arg}: expected a real number, got a {}",
            type_name(obj)
        ))
    })
}

/// The `clip` option: `None`, or a pair `(lo, hi)` of real numbers (checked in the core).
fn clip_arg(clip: Option<&Bound<'_, PyAny>>) -> PyResult<Option<(f64, f64)>> {
    let Some(obj) = clip.filter(|c| !c.is_none()) else {
        return Ok(None);
    };
    obj.extract::<(f64, f64)>().map(Some).map_err(|_| {
        PyValueError::new_err("clip: expected None or a pair (lo, hi) of real numbers")
    })
}

macro_rules! with_f64 {
    ($arg:literal, $obj:expr, |$a:ident| $body:expr) => {{
        let (array, shape) = array_arg::<f64>($arg, "float64", $obj)?;
        let ro = readonly($arg, &array)?;
        let $a = ArrayArg {
            data: c_order($arg, &ro)?,
            shape,
        };
        $body
    }};
}

/// The bit generator of a numpy `Generator`, reached through numpy's C interface for
/// extensions (the `capsule` of `rng.bit_generator`), with the lock that numpy's own methods
/// hold while they draw. It keeps the bit generator and its capsule alive.
struct BitGenerator {
    _bit_generator: Py<PyAny>,
    _capsule: Py<PyAny>,
    // The lock's bound `acquire` and `release`, looked up once: a rollout calls them at every
    // step, and the lookup was a third of their cost.
    acquire: Py<PyAny>,
    release: Py<PyAny>,
    raw: *mut bitgen_t,
}

// SAFETY: `raw` is dereferenced only in `draw`, by a thread that holds the bit generator's own
// lock (the one numpy's methods hold while they draw), and `_bit_generator` keeps what it
// points to alive. So the struct may move to, and be shared with, another thread.
unsafe impl Send for BitGenerator {}
unsafe impl Sync for BitGenerator {}

impl BitGenerator {
    fn of(rng: &Bound<'_, PyAny>) -> PyResult<Self> {
        let py = rng.py();
        let not_a_generator = || {
            PyValueError::new_err(format!(
                "rng: expected a numpy.random.Generator, got {}",
                type_name(rng)
            ))
        };
        let bit_generator = rng
            .getattr(intern!(py, "bit_generator"))
            .map_err(|_| not_a_generator())?;
        let capsule = bit_generator
            .getattr(intern!(py, "capsule"))
            .map_err(|_| not_a_generator())?
            .cast_into::<PyCapsule>()
            .map_err(|_| not_a_generator())?;
        let raw = capsule
            .pointer_checked(Some(c"BitGenerator"))
            .map_err(|_| not_a_generator())?
            .cast::<bitgen_t>()
            .as_ptr();
        let lock = bit_generator.getattr(intern!(py, "lock"))?;
        Ok(BitGenerator {
            acquire: lock.getattr(intern!(py, "acquire"))?.unbind(),
            release: lock.getattr(intern!(py, "release"))?.unbind(),
            _bit_generator: bit_generator.unbind(),
            _capsule: capsule.into_any().unbind(),
            raw,
        })
    }

    /// Runs `f` with uniform draws in [0, 1), holding the lock for the length of the call.
    fn draw<R>(&self, py: Python<'_>, f: impl FnOnce(&mut dyn FnMut() -> f64) -> R) -> PyResult<R> {
        self.acquire.bind(py).call0()?;
        // Released when this returns, and on any unwind too, so the Generator never stays locked.
        struct Release<'a, 'py>(&'a Bound<'py, PyAny>);
        impl Drop for Release<'_, '_> {
            fn drop(&mut self) {
                let _ = self.0.call0();
            }
        }
        let _release = Release(self.release.bind(py));
        let bitgen = self.raw;
        // SAFETY: `bitgen` points into `self._bit_generator`, which this struct keeps alive, and
        // we hold its lock, so no other thread draws from the same state meanwhile.
        let mut uniform = || unsafe { ((*bitgen).next_double)((*bitgen).state) };
        Ok(f(&mut uniform))
    }
}

/// Runs `f` with uniform draws in [0, 1) from the bit generator of the numpy `Generator` `rng`.
fn with_bit_generator<R>(
    rng: &Bound<'_, PyAny>,
    f: impl FnOnce(&mut dyn FnMut() -> f64) -> R,
) -> PyResult<R> {
    BitGenerator::of(rng)?.draw(rng.py(), f)
}

/// Observations as `(N, obs_dim)`; a single observation `(obs_dim,)` counts as N = 1.
/// Returns the shape to use and whether the input was a single observation.
fn obs_shape(shape: &[usize]) -> (Vec<usize>, bool) {
    match shape {
        [d] => (vec![1, *d], true),
        _ => (shape.to_vec(), false),
    }
}

/// Gaussian MLP policy core: tanh hidden layers, linear mean, state-independent log-std.
/// θ is held here; the Python class `hapg.GaussianMLPPolicy` sets its initial value.
#[pyclass(module = "hapg._core")]
pub struct GaussianMLP {
    policy: GaussianPolicy,
    theta: Params,
    // The buffer of the θ before the last `set_params_along`, for the next one to fill.
    spare: Params,
    act_dim: usize,
}

/// Categorical MLP policy core: tanh hidden layers, linear logits.
#[pyclass(module = "hapg._core")]
pub struct CategoricalMLP {
    policy: CategoricalPolicy,
    theta: Params,
    // The buffer of the θ before the last `set_params_along`, for the next one to fill.
    spare: Params,
    n_actions: usize,
}

/// The methods that both policy classes share, written once, followed by the class's own
/// `$extra` methods (PyO3 allows one `#[pymethods]` block per class).
macro_rules! policy_methods {
    ($ty:ident, { $($extra:tt)* }) => {
        #[pymethods]
        impl $ty {
            $($extra)*

            /// d, the number of parameters.
            #[getter]
            fn num_params(&self) -> usize {
                self.policy.num_params()
            }

            /// Observation width.
            #[getter]
            fn obs_dim(&self) -> usize {
                self.policy.obs_dim()
            }

            /// A float64 copy of θ.
            fn get_params<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
                PyArray1::from_slice(py, self.theta.as_slice())
            }

            /// Replaces θ; it must be finite and of length d.
            fn set_params(&mut self, theta: &Bound<'_, PyAny>) -> PyResult<()> {
                with_f64!("theta", theta, |t| {
                    self.check_vector_shape("theta", &t.shape)?;
                    self.theta = self.policy.params("theta", t.data.into_owned())?;
                    Ok(())
                })
            }

            /// Replaces θ by `theta + alpha * direction`, computed as numpy computes it (the
            /// same bits) without numpy's two temporary arrays and the copy of `set_params`:
            /// the sampler sets a trajectory's point on the path this way, once an episode.
            /// Both arrays must be float64 `(d,)`, and the result finite.
            fn set_params_along(
                &mut self,
                theta: &Bound<'_, PyAny>,
                direction: &Bound<'_, PyAny>,
                alpha: f64,
            ) -> PyResult<()> {
                with_f64!("theta", theta, |t| {
                    with_f64!("direction", direction, |v| {
                        self.check_vector_shape("theta", &t.shape)?;
                        self.check_vector_shape("direction", &v.shape)?;
                        let buffer = std::mem::take(&mut self.spare);
                        let along = self.policy.params_along(&t.data, &v.data, alpha, buffer)?;
                        self.spare = std::mem::replace(&mut self.theta, along);
                        Ok(())
                    })
                })
            }

            /// log π(a_i | s_i) for every row, shape (N,).
            fn log_prob<'py>(
                &self,
                py: Python<'py>,
                obs: &Bound<'py, PyAny>,
                actions: &Bound<'py, PyAny>,
            ) -> PyResult<Bound<'py, PyArray1<f64>>> {
                with_f64!("obs", obs, |o| {
                    let acts = self.read_actions(actions, &o.shape)?;
                    let lp = py.detach(|| self.policy.log_prob(&self.theta, &o.data, &o.shape, &acts))?;
                    Ok(lp.into_pyarray(py))
                })
            }

            /// Σ_i w_i ∇ℓ_i, shape (d,).
            fn grad<'py>(
                &self,
                py: Python<'py>,
                obs: &Bound<'py, PyAny>,
                actions: &Bound<'py, PyAny>,
                weights: &Bound<'py, PyAny>,
            ) -> PyResult<Bound<'py, PyArray1<f64>>> {
                with_f64!("obs", obs, |o| with_f64!("weights", weights, |w| {
                    let acts = self.read_actions(actions, &o.shape)?;
                    let g = py.detach(|| {
                        self.policy.grad(&self.theta, &o.data, &o.shape, &acts, &w.data, &w.shape)
                    })?;
                    Ok(g.into_pyarray(py))
                }))
            }

            /// Σ_i w_i ∇²ℓ_i v, shape (d,).
            fn hvp<'py>(
                &self,
                py: Python<'py>,
                obs: &Bound<'py, PyAny>,
                actions: &Bound<'py, PyAny>,
                weights: &Bound<'py, PyAny>,
                v: &Bound<'py, PyAny>,
            ) -> PyResult<Bound<'py, PyArray1<f64>>> {
                with_f64!("obs", obs, |o| with_f64!("weights", weights, |w| with_f64!("v", v, |vv| {
                    let acts = self.read_actions(actions, &o.shape)?;
                    self.check_vector_shape("v", &vv.shape)?;
                    let hv = py.detach(|| {
                        self.policy.hvp(&self.theta, &o.data, &o.shape, &acts, &w.data, &w.shape, &vv.data)
                    })?;
                    Ok(hv.into_pyarray(py))
                })))
            }

            /// (g, delta): g = Σ_i w_i ∇ℓ_i and delta = Σ_τ Δ(θ; τ, v) of eq. (15), from one
            /// dual forward and one dual reverse pass.
            #[allow(clippy::type_complexity)]
            fn hapg_terms<'py>(
                &self,
                py: Python<'py>,
                obs: &Bound<'py, PyAny>,
                actions: &Bound<'py, PyAny>,
                weights: &Bound<'py, PyAny>,
                lengths: &Bound<'py, PyAny>,
                v: &Bound<'py, PyAny>,
            ) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>)> {
                let lengths = lengths_arg(lengths)?;
                with_f64!("obs", obs, |o| with_f64!("weights", weights, |w| with_f64!("v", v, |vv| {
                    let acts = self.read_actions(actions, &o.shape)?;
                    self.check_vector_shape("v", &vv.shape)?;
                    let (g, delta) = py.detach(|| {
                        self.policy.hapg_terms(
                            &self.theta, &o.data, &o.shape, &acts, &w.data, &w.shape, &lengths, &vv.data,
                        )
                    })?;
                    Ok((g.into_pyarray(py), delta.into_pyarray(py)))
                })))
            }

            /// Σ_τ Δ(θ_prev + a_τ v; τ, v) of eq. (15), each trajectory at its own θ(a_τ); the
            /// policy's own θ is not used.
            #[allow(clippy::too_many_arguments)]
            fn hapg_correction<'py>(
                &self,
                py: Python<'py>,
                obs: &Bound<'py, PyAny>,
                actions: &Bound<'py, PyAny>,
                weights: &Bound<'py, PyAny>,
                lengths: &Bound<'py, PyAny>,
                theta_prev: &Bound<'py, PyAny>,
                v: &Bound<'py, PyAny>,
                alphas: &Bound<'py, PyAny>,
            ) -> PyResult<Bound<'py, PyArray1<f64>>> {
                let lengths = lengths_arg(lengths)?;
                with_f64!("obs", obs, |o| with_f64!("weights", weights, |w| with_f64!("theta_prev", theta_prev, |tp| with_f64!("v", v, |vv| with_f64!("alphas", alphas, |al| {
                    let acts = self.read_actions(actions, &o.shape)?;
                    self.check_vector_shape("theta_prev", &tp.shape)?;
                    self.check_vector_shape("v", &vv.shape)?;
                    if al.shape.len() != 1 {
                        return Err(PyValueError::new_err(format!(
                            "alphas: expected shape (n_traj,), got {}",
                            crate::error::shape_str(&al.shape)
                        )));
                    }
                    let delta = py.detach(|| {
                        self.policy.hapg_correction(
                            &tp.data, &vv.data, &al.data, &o.data, &o.shape, &acts, &w.data, &w.shape, &lengths,
                        )
                    })?;
                    Ok(delta.into_pyarray(py))
                })))))
            }

            /// (g, a, log_weights) of the importance-weighted correction: g = Σ_h Ψ_h ∇ℓ_h(θ) and
            /// a = Σ_h Ψ̃_h ∇ℓ_h(θ'), θ' = theta_anchor (see hapg_core::importance).
            #[allow(clippy::too_many_arguments, clippy::type_complexity)]
            #[pyo3(signature = (obs, actions, rewards, baseline, lengths, discount, theta_anchor, *, per_decision=false, clip=None, self_normalize=false))]
            fn importance_terms<'py>(
                &self,
                py: Python<'py>,
                obs: &Bound<'py, PyAny>,
                actions: &Bound<'py, PyAny>,
                rewards: &Bound<'py, PyAny>,
                baseline: &Bound<'py, PyAny>,
                lengths: &Bound<'py, PyAny>,
                discount: &Bound<'py, PyAny>,
                theta_anchor: &Bound<'py, PyAny>,
                per_decision: bool,
                clip: Option<&Bound<'py, PyAny>>,
                self_normalize: bool,
            ) -> PyResult<(Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>)> {
                let lengths = lengths_arg(lengths)?;
                let discount = number_arg("discount", discount)?;
                let clip = clip_arg(clip)?;
                let weighting = Weighting { per_decision, clip, self_normalize };
                with_f64!("obs", obs, |o| with_f64!("rewards", rewards, |r| with_f64!("baseline", baseline, |b| with_f64!("theta_anchor", theta_anchor, |ta| {
                    let acts = self.read_actions(actions, &o.shape)?;
                    self.check_vector_shape("theta_anchor", &ta.shape)?;
                    let terms = py.detach(|| {
                        self.policy.importance_terms(
                            &self.theta, &ta.data, &o.data, &o.shape, &acts, &r.data, &r.shape,
                            &b.data, &b.shape, &lengths, discount, weighting,
                        )
                    })?;
                    Ok((
                        terms.g.into_pyarray(py),
                        terms.a.into_pyarray(py),
                        terms.log_weights.into_pyarray(py),
                    ))
                }))))
            }

            /// log ω_j (n_traj,), or log ω_{j,1:h} (N,) with per_decision, from two forward passes.
            #[pyo3(signature = (obs, actions, lengths, theta_anchor, *, per_decision=false))]
            fn log_weights<'py>(
                &self,
                py: Python<'py>,
                obs: &Bound<'py, PyAny>,
                actions: &Bound<'py, PyAny>,
                lengths: &Bound<'py, PyAny>,
                theta_anchor: &Bound<'py, PyAny>,
                per_decision: bool,
            ) -> PyResult<Bound<'py, PyArray1<f64>>> {
                let lengths = lengths_arg(lengths)?;
                with_f64!("obs", obs, |o| with_f64!("theta_anchor", theta_anchor, |ta| {
                    let acts = self.read_actions(actions, &o.shape)?;
                    self.check_vector_shape("theta_anchor", &ta.shape)?;
                    let lw = py.detach(|| {
                        self.policy.log_weights(
                            &self.theta, &ta.data, &o.data, &o.shape, &acts, &lengths, per_decision,
                        )
                    })?;
                    Ok(lw.into_pyarray(py))
                }))
            }

            /// Multiply-adds per sample of one forward pass (for FLOP counts).
            #[getter]
            fn macs_per_sample(&self) -> usize {
                self.policy.macs_per_sample()
            }
        }

        impl $ty {
            /// N for an observation batch `(N, obs_dim)`, checked before the actions are read.
            fn batch_rows(&self, obs_shape: &[usize]) -> PyResult<usize> {
                match obs_shape {
                    [n, d] if *d == self.policy.obs_dim() => Ok(*n),
                    _ => Err(Error::Shape {
                        arg: "obs",
                        expected: format!("(N, {})", self.policy.obs_dim()),
                        got: crate::error::shape_str(obs_shape),
                    }
                    .into()),
                }
            }

            fn check_vector_shape(&self, arg: &'static str, shape: &[usize]) -> PyResult<()> {
                if shape.len() != 1 {
                    return Err(Error::Shape {
                        arg,
                        expected: format!("({},)", self.policy.num_params()),
                        got: crate::error::shape_str(shape),
                    }
                    .into());
                }
                Ok(())
            }

            /// The MLP output for `obs`, and whether `obs` was a single observation.
            fn output_for(&self, py: Python<'_>, obs: &Bound<'_, PyAny>) -> PyResult<(Vec<f64>, usize, bool)> {
                with_f64!("obs", obs, |o| {
                    let (shape, single) = obs_shape(&o.shape);
                    // Releasing the GIL costs more than one observation's forward pass.
                    let out = if single {
                        self.policy.output(&self.theta, &o.data, &shape)?
                    } else {
                        py.detach(|| self.policy.output(&self.theta, &o.data, &shape))?
                    };
                    Ok((out, shape[0], single))
                })
            }
        }
    };
}

policy_methods!(GaussianMLP, {
    /// Layers `[obs_dim, *hidden_sizes, act_dim]`; θ starts at zero.
    #[new]
    fn new(obs_dim: usize, act_dim: usize, hidden_sizes: Vec<usize>) -> PyResult<Self> {
        let policy = GaussianPolicy::gaussian(obs_dim, &hidden_sizes, act_dim)?;
        let theta = policy.params("theta", zeros(policy.num_params(), "theta")?)?;
        Ok(GaussianMLP {
            policy,
            theta,
            spare: Params::default(),
            act_dim,
        })
    }

    /// Action width.
    #[getter]
    fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// The mean action μ(s): `(act_dim,)` for one observation, `(N, act_dim)` for a batch.
    fn mode<'py>(&self, py: Python<'py>, obs: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let (mean, n, single) = self.output_for(py, obs)?;
        self.actions_out(py, mean, n, single)
    }

    /// μ(s) + exp(λ) ⊙ z with z ~ N(0, I) drawn from the numpy `Generator` `rng`.
    fn sample<'py>(
        &self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
        rng: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        with_f64!("obs", obs, |o| {
            let (shape, single) = obs_shape(&o.shape);
            let actions = with_bit_generator(rng, |uniform| {
                self.policy.sample(&self.theta, &o.data, &shape, uniform)
            })??;
            self.actions_out(py, actions, shape[0], single)
        })
    }

    /// A stepper for one rollout (see `GaussianStepper`): it draws from `rng` and clips to
    /// `[low, high]`, and reserves room for `capacity` steps (a hint: it grows past it).
    fn stepper(
        slf: &Bound<'_, Self>,
        rng: &Bound<'_, PyAny>,
        low: &Bound<'_, PyAny>,
        high: &Bound<'_, PyAny>,
        capacity: usize,
    ) -> PyResult<GaussianStepper> {
        let (obs_dim, act_dim) = {
            let me = slf
                .try_borrow()
                .map_err(|_| PyRuntimeError::new_err("the policy is being changed elsewhere"))?;
            (me.policy.obs_dim(), me.act_dim)
        };
        let bound = |arg: &str, b: &Bound<'_, PyAny>| -> PyResult<Vec<f64>> {
            let (array, shape) = array_arg::<f64>(arg, "float64", b)?;
            if shape != [act_dim] {
                return Err(PyValueError::new_err(format!(
                    "{arg}: expected shape ({act_dim},), got {shape:?}"
                )));
            }
            Ok(c_order(arg, &readonly(arg, &array)?)?.into_owned())
        };
        let (low, high) = (bound("low", low)?, bound("high", high)?);
        if let Some(i) =
            (0..act_dim).find(|&i| low[i].is_nan() || high[i].is_nan() || low[i] > high[i])
        {
            return Err(PyValueError::new_err(format!(
                "low, high: expected low <= high with neither NaN, got {} and {} in entry {i}",
                low[i], high[i]
            )));
        }
        Ok(GaussianStepper {
            policy: slf.clone().unbind(),
            kept: Observations::new(rng, obs_dim, capacity)?,
            low,
            high,
            actions: reserved(capacity, act_dim)?,
            act_dim,
        })
    }
});

/// Room for `capacity` steps of `width` values, or a MemoryError naming `capacity`.
fn reserved<T>(capacity: usize, width: usize) -> PyResult<Vec<T>> {
    let what = match width {
        1 => format!("{capacity} steps"),
        _ => format!("{capacity} steps of {width} values"),
    };
    allocated(capacity.saturating_mul(width), "capacity", &what)
}

/// What the steppers of both policies keep for one rollout: the generator the actions are
/// drawn from, and the observations, a row a step.
struct Observations {
    rng: BitGenerator,
    rows: Vec<f64>,
    obs_dim: usize,
}

impl Observations {
    fn new(rng: &Bound<'_, PyAny>, obs_dim: usize, capacity: usize) -> PyResult<Self> {
        Ok(Observations {
            rng: BitGenerator::of(rng)?,
            rows: reserved(capacity, obs_dim)?,
            obs_dim,
        })
    }

    /// Keeps `obs` (a float64 `(obs_dim,)` array; other dtypes are converted) as a new row,
    /// and returns where the row starts.
    fn keep<'py>(&mut self, py: Python<'py>, obs: &Bound<'py, PyAny>) -> PyResult<usize> {
        if let Ok(array) = obs.cast::<PyArrayDyn<f64>>() {
            return self.keep_array(array);
        }
        // A float32 observation (Gymnasium's classic-control envs give them) is widened here,
        // exactly as numpy.asarray(obs, float64) would, without that call each step.
        if let Ok(array) = obs.cast::<PyArrayDyn<f32>>() {
            return self.keep_array(array);
        }
        let numpy = PyModule::import(py, intern!(py, "numpy"))?;
        let converted = numpy
            .getattr(intern!(py, "asarray"))?
            .call1((obs, intern!(py, "float64")))?;
        let (array, _) = array_arg::<f64>("obs", "float64", &converted)?;
        self.keep_array(&array)
    }

    /// [`Observations::keep`] for a numpy array of `T`, widened to float64.
    fn keep_array<T: Element + Copy + Into<f64>>(
        &mut self,
        array: &Bound<'_, PyArrayDyn<T>>,
    ) -> PyResult<usize> {
        self.check_shape(array.shape())?;
        let start = self.rows.len();
        // The observation is copied at once, with the GIL held, so it skips rust-numpy's
        // borrow tracking (a lookup in a table shared by every extension, twice a step).
        // SAFETY: the slice is read with the GIL held and copied before anything else runs,
        // and hapg holds no mutable borrow of an observation.
        match unsafe { array.as_slice() } {
            Ok(values) => self.rows.extend(values.iter().map(|&x| x.into())),
            // not contiguous
            Err(_) => self
                .rows
                .extend(array.to_owned_array().iter().map(|&x| x.into())),
        }
        Ok(start)
    }

    fn check_shape(&self, shape: &[usize]) -> PyResult<()> {
        let d = self.obs_dim;
        if shape != [d] {
            return Err(PyValueError::new_err(format!(
                "obs: expected one observation of shape ({d},), got {shape:?}"
            )));
        }
        Ok(())
    }

    /// Keeps `obs` as a new row and returns `sample(policy, row, uniform)`, the action drawn
    /// for it with the generator's uniforms, `policy` borrowed for the draw. The observation
    /// comes first: converting one that is not an array runs Python code, which must not find
    /// the policy borrowed. If the borrow or the draw fails, nothing is kept (see `refuse`).
    fn keep_and_sample<P, R>(
        &mut self,
        py: Python<'_>,
        obs: &Bound<'_, PyAny>,
        episode_step: Option<usize>,
        policy: &Py<P>,
        sample: impl FnOnce(&P, &[f64], &mut dyn FnMut() -> f64) -> crate::error::Result<R>,
    ) -> PyResult<R>
    where
        P: pyo3::PyClass<Frozen = pyo3::pyclass::boolean_struct::False>,
    {
        let start = self.keep(py, obs)?;
        let Ok(policy) = policy.try_borrow(py) else {
            self.rows.truncate(start);
            return Err(PyRuntimeError::new_err(
                "the policy is being changed elsewhere",
            ));
        };
        let row = &self.rows[start..];
        let drawn = self.rng.draw(py, |uniform| sample(&policy, row, uniform));
        drawn
            .and_then(|sampled| sampled.map_err(PyErr::from))
            .map_err(|e| self.refuse(start, episode_step, e))
    }

    /// Drops the row kept at `start`, whose draw failed with `error` (nothing is kept for a
    /// refused observation), and returns the error to raise. The core refuses an observation
    /// that is not finite; in an episode (`episode_step` is the step's index) it is named
    /// here, once refused, as a `NonFiniteObservation` (no second scan on every step).
    fn refuse(&mut self, start: usize, episode_step: Option<usize>, error: PyErr) -> PyErr {
        let row = &self.rows[start..];
        let error = match (episode_step, row.iter().position(|x| !x.is_finite())) {
            (Some(step), Some(entry)) => {
                NonFiniteObservation::new_err(non_finite_message(row[entry], entry, step))
            }
            _ => error,
        };
        self.rows.truncate(start);
        error
    }

    fn len(&self) -> usize {
        self.rows.len() / self.obs_dim
    }

    /// The rows kept, `(n, obs_dim)`, as a new array; none are kept afterwards.
    fn take<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let n = self.len();
        let rows = Array2::from_shape_vec((n, self.obs_dim), std::mem::take(&mut self.rows))
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok(rows.into_pyarray(py))
    }
}

/// One episode from its first observation `obs`: for each step `h` up to `horizon`,
/// `keep_and_draw(obs, h)` keeps the step and gives the env's action, then `env_step(action)`
/// (the env's `step`, with Gymnasium's `(obs, reward, terminated, truncated, info)`), until
/// `terminated` or `truncated`. Returns the rewards (float64, one a step), whether it ended by
/// `terminated`, and the seconds spent inside `env_step`. The loop runs here rather than in
/// Python: that saved 0.3 µs a step outside the env on Reacher's net (two alternated runs
/// each of `python benchmarks/profile_iteration.py Reacher-v5 stormpg --step-scale 0.01
/// --probes 60000`). An error of `env_step` passes through as it is.
fn run_episode<'py>(
    py: Python<'py>,
    env_step: &Bound<'py, PyAny>,
    obs: &Bound<'py, PyAny>,
    horizon: usize,
    mut keep_and_draw: impl FnMut(&Bound<'py, PyAny>, usize) -> PyResult<Bound<'py, PyAny>>,
) -> PyResult<(Bound<'py, PyArray1<f64>>, bool, f64)> {
    let mut obs = obs.clone();
    let mut rewards = allocated::<f64>(horizon.min(1 << 16), "horizon", "the rewards")?;
    let mut env_seconds = 0.0;
    let mut terminated = false;
    for h in 0..horizon {
        let action = keep_and_draw(&obs, h)?;
        let started = Instant::now();
        let result = env_step.call1((action,))?;
        env_seconds += started.elapsed().as_secs_f64();
        let (next_obs, reward, ended, cut) = step_result(&result)?;
        rewards.push(reward);
        if ended || cut {
            terminated = ended;
            break;
        }
        obs = next_obs;
    }
    Ok((rewards.into_pyarray(py), terminated, env_seconds))
}

/// The sampler's per-step work for one rollout of a Gaussian policy, in one call a step: it
/// keeps each observation, draws the action exactly as `GaussianMLP.sample` does (with the
/// policy's θ at the time of the step), keeps it unclipped, and returns it clipped for the
/// env. `take` hands over the observations and actions kept. It looks up the generator and
/// the bounds once per rollout instead of once a step, and writes no numpy row. Any thread may
/// call it; a call while another thread's is under way is a RuntimeError.
#[pyclass(module = "hapg._core")]
pub struct GaussianStepper {
    policy: Py<GaussianMLP>,
    kept: Observations,
    low: Vec<f64>,
    high: Vec<f64>,
    actions: Vec<f64>,
    act_dim: usize,
}

#[pymethods]
impl GaussianStepper {
    /// Keeps `obs` (a float64 `(obs_dim,)` array; other dtypes are converted), draws its
    /// action, keeps it, and returns it clipped to `[low, high]`. A non-finite observation is
    /// a ValueError, and nothing is kept for it.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.keep_and_draw(py, obs, None)
    }

    /// One episode of `env_step` from its first observation `obs`, each step as `step` does
    /// it, the env given the clipped action: see `run_episode`. Returns the rewards, whether
    /// the episode ended by `terminated`, and the seconds inside `env_step`. An observation
    /// that is not finite raises `NonFiniteObservation`, naming the step.
    fn episode<'py>(
        &mut self,
        py: Python<'py>,
        env_step: &Bound<'py, PyAny>,
        obs: &Bound<'py, PyAny>,
        horizon: usize,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, bool, f64)> {
        run_episode(py, env_step, obs, horizon, |obs, h| {
            Ok(self.keep_and_draw(py, obs, Some(h))?.into_any())
        })
    }

    /// The steps kept so far.
    fn __len__(&self) -> usize {
        self.kept.len()
    }

    /// The observations `(n, obs_dim)` and unclipped actions `(n, act_dim)` kept, as new
    /// arrays; the stepper is empty afterwards.
    #[allow(clippy::type_complexity)]
    fn take<'py>(
        &mut self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>)> {
        let n = self.kept.len();
        let actions = Array2::from_shape_vec((n, self.act_dim), std::mem::take(&mut self.actions))
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok((self.kept.take(py)?, actions.into_pyarray(py)))
    }
}

impl GaussianStepper {
    /// What `step` does; in an episode, `episode_step` is the step's index.
    fn keep_and_draw<'py>(
        &mut self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
        episode_step: Option<usize>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let action =
            self.kept
                .keep_and_sample(py, obs, episode_step, &self.policy, |p, row, uniform| {
                    p.policy.sample(&p.theta, row, &[1, row.len()], uniform)
                })?;
        // Written straight into a numpy-owned array: a Vec handed to numpy would bring a
        // second Python object, its owner, every step.
        let clipped = PyArray1::from_iter(
            py,
            action
                .iter()
                .zip(self.low.iter().zip(&self.high))
                .map(|(a, (low, high))| a.max(*low).min(*high)),
        );
        self.actions.extend_from_slice(&action);
        Ok(clipped)
    }
}

/// The sampler's per-step work for one rollout of a categorical policy, as `GaussianStepper`
/// does it for a Gaussian one: each step keeps the observation, draws the action exactly as
/// `CategoricalMLP.sample` does, keeps it, and gives it to the env as an int.
#[pyclass(module = "hapg._core")]
pub struct CategoricalStepper {
    policy: Py<CategoricalMLP>,
    kept: Observations,
    actions: Vec<i64>,
}

#[pymethods]
impl CategoricalStepper {
    /// Keeps `obs` (a float64 `(obs_dim,)` array; other dtypes are converted), draws its
    /// action, keeps it, and returns it. A non-finite observation is a ValueError, and
    /// nothing is kept for it.
    fn step(&mut self, py: Python<'_>, obs: &Bound<'_, PyAny>) -> PyResult<i64> {
        self.keep_and_draw(py, obs, None)
    }

    /// One episode of `env_step` from its first observation `obs`, each step as `step` does
    /// it: see `GaussianStepper.episode`.
    fn episode<'py>(
        &mut self,
        py: Python<'py>,
        env_step: &Bound<'py, PyAny>,
        obs: &Bound<'py, PyAny>,
        horizon: usize,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, bool, f64)> {
        run_episode(py, env_step, obs, horizon, |obs, h| {
            Ok(self
                .keep_and_draw(py, obs, Some(h))?
                .into_pyobject(py)?
                .into_any())
        })
    }

    /// The steps kept so far.
    fn __len__(&self) -> usize {
        self.kept.len()
    }

    /// The observations `(n, obs_dim)` and the actions (int64 `(n,)`) kept, as new arrays;
    /// the stepper is empty afterwards.
    #[allow(clippy::type_complexity)]
    fn take<'py>(
        &mut self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<i64>>)> {
        let actions = std::mem::take(&mut self.actions).into_pyarray(py);
        Ok((self.kept.take(py)?, actions))
    }
}

impl CategoricalStepper {
    /// What `step` does; in an episode, `episode_step` is the step's index.
    fn keep_and_draw(
        &mut self,
        py: Python<'_>,
        obs: &Bound<'_, PyAny>,
        episode_step: Option<usize>,
    ) -> PyResult<i64> {
        let picks =
            self.kept
                .keep_and_sample(py, obs, episode_step, &self.policy, |p, row, uniform| {
                    p.policy.sample(&p.theta, row, &[1, row.len()], uniform)
                })?;
        let action = picks[0] as i64;
        self.actions.push(action);
        Ok(action)
    }
}

/// What `hapg.sampling` has always said of an observation that is not finite (numpy's
/// spelling of the value: nan, inf, -inf).
fn non_finite_message(value: f64, entry: usize, step: usize) -> String {
    let value = if value.is_nan() {
        "nan".to_string()
    } else {
        value.to_string()
    };
    format!(
        "the env returned an observation that is not finite ({value} in its entry {entry}, at \
         step {step} of an episode); the simulation may have become unstable"
    )
}

/// Gymnasium's `(obs, reward, terminated, truncated, info)`: the observation, the reward as a
/// float, and the two flags by Python truth; a TypeError naming what came back otherwise.
fn step_result<'py>(result: &Bound<'py, PyAny>) -> PyResult<(Bound<'py, PyAny>, f64, bool, bool)> {
    let not_five = || {
        PyTypeError::new_err(format!(
            "the env's step returned {}, not (obs, reward, terminated, truncated, info)",
            describe(result)
        ))
    };
    let items = result.cast::<PyTuple>().map_err(|_| not_five())?;
    if items.len() != 5 {
        return Err(not_five());
    }
    let reward = items.get_item(1)?;
    let reward = reward.extract::<f64>().map_err(|_| {
        PyTypeError::new_err(format!(
            "the env's step returned a reward of {}, not a real number",
            describe(&reward)
        ))
    })?;
    Ok((
        items.get_item(0)?,
        reward,
        items.get_item(2)?.is_truthy()?,
        items.get_item(3)?.is_truthy()?,
    ))
}

/// "a tuple of 4 items", "a str": for error messages about what an env returned.
fn describe(obj: &Bound<'_, PyAny>) -> String {
    match obj.cast::<PyTuple>() {
        Ok(t) => format!("a tuple of {} items", t.len()),
        Err(_) => format!("a {}", type_name(obj)),
    }
}

/// The name of `obj`'s type, for error messages.
fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_default()
}

impl GaussianMLP {
    fn read_actions(&self, actions: &Bound<'_, PyAny>, obs_shape: &[usize]) -> PyResult<Vec<f64>> {
        let n = self.batch_rows(obs_shape)?;
        with_f64!("actions", actions, |a| {
            check_continuous_actions(&a.data, &a.shape, n, self.policy.head().action_width())?;
            Ok(a.data.into_owned())
        })
    }

    fn actions_out<'py>(
        &self,
        py: Python<'py>,
        values: Vec<f64>,
        n: usize,
        single: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        if single {
            // A new numpy array holding a copy: for a few values, cheaper than handing numpy
            // the Vec to own.
            return Ok(PyArray1::from_slice(py, &values).into_any());
        }
        let array = Array2::from_shape_vec((n, self.act_dim), values)
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok(PyArray2::from_owned_array(py, array).into_any())
    }
}

policy_methods!(CategoricalMLP, {
    /// Layers `[obs_dim, *hidden_sizes, n_actions]`; θ starts at zero.
    #[new]
    fn new(obs_dim: usize, n_actions: usize, hidden_sizes: Vec<usize>) -> PyResult<Self> {
        let policy = CategoricalPolicy::categorical(obs_dim, &hidden_sizes, n_actions)?;
        let theta = policy.params("theta", zeros(policy.num_params(), "theta")?)?;
        Ok(CategoricalMLP {
            policy,
            theta,
            spare: Params::default(),
            n_actions,
        })
    }

    /// Number of actions.
    #[getter]
    fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// Action probabilities: (n_actions,) for one observation, (N, n_actions) for a batch.
    fn probs<'py>(&self, py: Python<'py>, obs: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        with_f64!("obs", obs, |o| {
            let (shape, single) = obs_shape(&o.shape);
            let p = py.detach(|| self.policy.probs(&self.theta, &o.data, &shape))?;
            if single {
                return Ok(p.into_pyarray(py).into_any());
            }
            let array = Array2::from_shape_vec((shape[0], self.n_actions), p)
                .map_err(|e| PyValueError::new_err(e.to_string()))?;
            Ok(PyArray2::from_owned_array(py, array).into_any())
        })
    }

    /// The most likely action: an int for one observation, int64 (N,) for a batch.
    fn mode<'py>(&self, py: Python<'py>, obs: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let (logits, n, single) = self.output_for(py, obs)?;
        let m = self.n_actions;
        let best: Vec<i64> = logits
            .chunks_exact(m)
            .map(|row| {
                let mut arg = 0;
                for (i, &x) in row.iter().enumerate() {
                    if x > row[arg] {
                        arg = i;
                    }
                }
                arg as i64
            })
            .collect();
        debug_assert_eq!(best.len(), n);
        Ok(if single {
            best[0].into_pyobject(py)?.into_any()
        } else {
            best.into_pyarray(py).into_any()
        })
    }

    /// A stepper for one rollout (see `CategoricalStepper`): it draws from `rng`, and reserves
    /// room for `capacity` steps (a hint: it grows past it).
    fn stepper(
        slf: &Bound<'_, Self>,
        rng: &Bound<'_, PyAny>,
        capacity: usize,
    ) -> PyResult<CategoricalStepper> {
        let obs_dim = slf
            .try_borrow()
            .map_err(|_| PyRuntimeError::new_err("the policy is being changed elsewhere"))?
            .policy
            .obs_dim();
        Ok(CategoricalStepper {
            policy: slf.clone().unbind(),
            kept: Observations::new(rng, obs_dim, capacity)?,
            actions: reserved(capacity, 1)?,
        })
    }

    /// An action drawn by inverse CDF with one uniform from the numpy `Generator` `rng` per
    /// observation: an int for one observation, int64 (N,) for a batch.
    fn sample<'py>(
        &self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
        rng: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        with_f64!("obs", obs, |o| {
            let (shape, single) = obs_shape(&o.shape);
            let picks = with_bit_generator(rng, |uniform| {
                self.policy.sample(&self.theta, &o.data, &shape, uniform)
            })??;
            let picks: Vec<i64> = picks.into_iter().map(|a| a as i64).collect();
            Ok(if single {
                picks[0].into_pyobject(py)?.into_any()
            } else {
                picks.into_pyarray(py).into_any()
            })
        })
    }
});

impl CategoricalMLP {
    fn read_actions(
        &self,
        actions: &Bound<'_, PyAny>,
        obs_shape: &[usize],
    ) -> PyResult<Vec<usize>> {
        let n = self.batch_rows(obs_shape)?;
        let (array, shape) = array_arg::<i64>("actions", "int64", actions)?;
        let ro = readonly("actions", &array)?;
        Ok(check_discrete_actions(
            &c_order("actions", &ro)?,
            &shape,
            n,
            self.policy.head().out_dim(),
        )?)
    }
}

/// Sets the number of threads that batched calls use (results do not depend on it).
#[pyfunction]
fn set_num_threads(threads: &Bound<'_, PyAny>) -> PyResult<()> {
    let max = crate::parallel::MAX_THREADS;
    // Any Python int is taken, so that a negative or huge count gets the range's message
    // rather than PyO3's overflow error.
    if !threads.is_instance_of::<pyo3::types::PyInt>() {
        return Err(PyTypeError::new_err(format!(
            "threads: expected a whole number, got {}",
            threads.repr()?
        )));
    }
    match threads.extract::<i128>() {
        Ok(count) if (1..=max as i128).contains(&count) => {
            crate::parallel::set_num_threads(count as usize);
            Ok(())
        }
        _ => Err(PyValueError::new_err(format!(
            "threads: expected a count from 1 to {max}, got {}",
            threads.repr()?
        ))),
    }
}

/// While `on`, batched calls from the calling thread run on it alone (same bits).
#[pyfunction]
fn set_caller_only(on: bool) {
    crate::parallel::set_caller_only(on);
}

/// The number of threads that batched calls use.
#[pyfunction]
fn num_threads() -> usize {
    crate::parallel::num_threads()
}

/// A 1-d int64 array argument, copied out.
fn int64_vector_arg(arg: &'static str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<i64>> {
    let (array, shape) = array_arg::<i64>(arg, "int64", obj)?;
    check_vector(arg, &shape)?;
    let ro = readonly(arg, &array)?;
    let values = c_order(arg, &ro)?.into_owned();
    Ok(values)
}

/// Checks that `shape` is 1-d, naming `arg`.
fn check_vector(arg: &str, shape: &[usize]) -> PyResult<()> {
    if shape.len() != 1 {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected a 1-d array, got shape {}",
            crate::error::shape_str(shape)
        )));
    }
    Ok(())
}

/// Runs `f` on the steps of `obs` (N, obs_dim) and `step_index` (N,).
fn with_steps<R>(
    obs: &Bound<'_, PyAny>,
    step_index: &Bound<'_, PyAny>,
    f: impl FnOnce(crate::baseline::Steps<'_>) -> PyResult<R>,
) -> PyResult<R> {
    let steps = int64_vector_arg("step_index", step_index)?;
    with_f64!("obs", obs, |o| {
        if o.shape.len() != 2 || o.shape[0] != steps.len() {
            return Err(PyValueError::new_err(format!(
                "obs: expected shape ({}, obs_dim) to match step_index, got {}",
                steps.len(),
                crate::error::shape_str(&o.shape)
            )));
        }
        f(crate::baseline::Steps {
            obs: &o.data,
            obs_dim: o.shape[1],
            step_index: &steps,
        })
    })
}

/// The linear baseline's ridge weights for the features of `obs` and `step_index`, fitted to
/// `targets` (see hapg/baselines.py), or None when the system is singular at every λ tried:
/// `reg_coeff`, then ten times as much, `attempts` values in all. One core, without the GIL.
#[pyfunction]
#[pyo3(signature = (obs, step_index, targets, reg_coeff, attempts = 5))]
fn linear_baseline_fit<'py>(
    py: Python<'py>,
    obs: &Bound<'py, PyAny>,
    step_index: &Bound<'py, PyAny>,
    targets: &Bound<'py, PyAny>,
    reg_coeff: f64,
    attempts: usize,
) -> PyResult<Option<Bound<'py, PyArray1<f64>>>> {
    with_steps(obs, step_index, |steps| {
        with_f64!("targets", targets, |t| {
            check_vector("targets", &t.shape)?;
            let w = py.detach(|| crate::baseline::fit(&steps, &t.data, reg_coeff, attempts))?;
            Ok(w.map(|w| w.into_pyarray(py)))
        })
    })
}

/// φ(s_h, h)·w for every row of `obs` and `step_index`, shape (N,).
#[pyfunction]
fn linear_baseline_predict<'py>(
    py: Python<'py>,
    obs: &Bound<'py, PyAny>,
    step_index: &Bound<'py, PyAny>,
    weights: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    with_steps(obs, step_index, |steps| {
        with_f64!("weights", weights, |w| {
            check_vector("weights", &w.shape)?;
            let b = py.detach(|| crate::baseline::predict(&steps, &w.data))?;
            Ok(b.into_pyarray(py))
        })
    })
}

/// Σ_{i≥h} γ^{i−h} r_i within each trajectory of `lengths`, shape (N,).
#[pyfunction]
fn reward_to_go<'py>(
    py: Python<'py>,
    rewards: &Bound<'py, PyAny>,
    lengths: &Bound<'py, PyAny>,
    gamma: f64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let lengths = lengths_arg(lengths)?;
    with_f64!("rewards", rewards, |r| {
        check_vector("rewards", &r.shape)?;
        let g = crate::baseline::reward_to_go(&r.data, &lengths, gamma)?;
        Ok(g.into_pyarray(py))
    })
}

/// The step `h` of every row within its trajectory, for trajectories of `lengths` laid end to
/// end, shape (N,): `Batch.step_index`, in one call.
#[pyfunction]
fn step_index<'py>(
    py: Python<'py>,
    lengths: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let lengths = lengths_arg(lengths)?;
    Ok(crate::batch::step_index(&lengths)?.into_pyarray(py))
}

/// The masked CRC-32C of `data`, as a TFRecord (TensorBoard's event file) stores it.
#[pyfunction]
fn masked_crc32c(data: &[u8]) -> u32 {
    crate::crc32c::masked_crc32c(data)
}

/// The Rust core of hapg.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("__git_commit__", env!("HAPG_GIT_COMMIT"))?;
    m.add("CHUNK", crate::parallel::CHUNK)?;
    m.add_class::<GaussianMLP>()?;
    m.add_class::<CategoricalMLP>()?;
    m.add_class::<GaussianStepper>()?;
    m.add_class::<CategoricalStepper>()?;
    m.add(
        "NonFiniteObservation",
        m.py().get_type::<NonFiniteObservation>(),
    )?;
    m.add_function(wrap_pyfunction!(set_num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(set_caller_only, m)?)?;
    m.add_function(wrap_pyfunction!(linear_baseline_fit, m)?)?;
    m.add_function(wrap_pyfunction!(linear_baseline_predict, m)?)?;
    m.add_function(wrap_pyfunction!(reward_to_go, m)?)?;
    m.add_function(wrap_pyfunction!(step_index, m)?)?;
    m.add_function(wrap_pyfunction!(masked_crc32c, m)?)?;
    Ok(())
}
