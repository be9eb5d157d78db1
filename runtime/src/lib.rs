//! ftact's runtime: what runs the model's graphs (ftact_model::graph, built per architecture in
//! ftact_model::arch) and the step API on top of them.
//!
//! - `exec/`: the executors (CPU; wgpu with the `wgpu` feature), each mapping graph ops to
//!   kernels without knowing any model;
//! - `handoff`: the wait-free triple buffer that hands plans from the planner to the actor;
//! - `engine`: open a model directory, set the instruction, plan / act / step (DESIGN §4);
//! - `trace`: one step with every named intermediate (DESIGN §3), on either executor.

pub mod engine;
pub mod exec;
pub mod handoff;
pub mod trace;

pub use engine::{Backend, Engine, Options};
