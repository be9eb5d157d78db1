//! Few-step diffusion samplers (placeholder; being written).
