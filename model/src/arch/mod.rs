//! The architectures of the step, one file each: the weight structs (nested as the tensor
//! names are; the only place that spells them) and the forward written once as graph ops
//! (graph.rs) that every executor runs: the Qwen2.5-VL vision tower (`vision`), the Qwen2.5
//! text decoder (`text`), the plan around it (`plan`: prefill, latent steps, spatial tokens,
//! waypoints, plan memory) and the RDT-style action model with its sampler (`action`).

pub mod action;
pub mod plan;
pub mod text;
pub mod vision;
