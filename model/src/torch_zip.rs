//! Minimal reader of PyTorch zip checkpoints (placeholder; being written).
