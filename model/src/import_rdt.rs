//! RDT-1B checkpoint import (placeholder; being written).
