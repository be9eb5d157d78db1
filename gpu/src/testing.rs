//! The GPU tests' adapter policy, shared by every crate's tests: one context per test process,
//! `None` (the test skips, saying so) when there is no adapter — unless `FTACT_REQUIRE_GPU=1`
//! (CI, with Mesa's llvmpipe installed), where a missing adapter fails. Any other error fails.
//! Not for controllers: they get `GpuError::NoAdapter` from [`GpuContext::new`] and decide.

use std::sync::{Arc, OnceLock};

use crate::{GpuContext, GpuError};

/// The process's shared test context (see the module header).
pub fn context() -> Option<Arc<GpuContext>> {
    static CTX: OnceLock<Result<Arc<GpuContext>, GpuError>> = OnceLock::new();
    let r = CTX.get_or_init(|| {
        let t = std::time::Instant::now();
        let c = GpuContext::new().map(Arc::new);
        if let Ok(c) = &c {
            eprintln!("GPU adapter: {} (context + pipelines in {:.2} s)", c.report(), t.elapsed().as_secs_f64());
        }
        c
    });
    match r {
        Ok(c) => Some(c.clone()),
        Err(e @ GpuError::NoAdapter { .. }) => {
            if std::env::var("FTACT_REQUIRE_GPU").as_deref() == Ok("1") {
                panic!("FTACT_REQUIRE_GPU=1 but: {e}");
            }
            eprintln!("SKIPPED: no GPU adapter ({e})");
            None
        }
        Err(e) => panic!("GPU context creation failed: {e}"),
    }
}
