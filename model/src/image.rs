//! Camera-frame preprocessing (placeholder; being written).
