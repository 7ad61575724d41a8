//! hapg_core: exact policy log-probs, gradients, Hessian-vector products and the Hessian-aided
//! policy-gradient correction of Shen et al. (ICML 2019), over flat batches of trajectories.
//!
//! - `gemm`: the matrix products of the MLP passes;
//! - [`mlp`]: the tanh MLP on chunks of samples, with real and dual-number passes;
//! - [`policy`]: the Gaussian and categorical heads;
//! - [`batch`]: a policy and its checked, batched calls;
//! - [`importance`]: the importance-weighted correction of the variance-reduced family;
//! - [`baseline`]: the linear feature baseline's features, ridge fit and predictions, and Ψ's
//!   discounted sums;
//! - `ridge`: the baseline fit's packed SYRK and blocked Cholesky;
//! - `scratch`: per-thread buffers that calls reuse;
//! - [`crc32c`]: the checksum of the TensorBoard event files the logger writes;
//! - [`parallel`]: the thread pool and the fixed chunking that keeps results bitwise stable.
#![deny(missing_docs)]

pub mod activation;
pub mod baseline;
pub mod batch;
mod cpu;
pub mod crc32c;
pub mod error;
mod gemm;
pub mod importance;
pub mod mlp;
pub mod parallel;
pub mod policy;
#[cfg(feature = "python")]
mod python;
mod ridge;
mod scratch;
#[cfg(test)]
mod test_values;

pub use batch::{CategoricalPolicy, GaussianPolicy, Policy};
pub use error::{Error, Result};
pub use importance::{ImportanceTerms, Weighting};
