//! A flag another thread raises to stop a running prediction: checked between the pipeline's
//! stages, images and UNet blocks, so a long request ends within one block's time.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use crate::error::{ModelError, Result};

#[derive(Debug, Clone, Default)]
pub struct Interrupt(Arc<AtomicBool>);

impl Interrupt {
    /// A flag no one has raised.
    pub fn new() -> Self {
        Self::default()
    }

    pub fn raise(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    pub fn is_raised(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// `Err(ModelError::Interrupted)` once raised.
    pub fn check(&self) -> Result<()> {
        if self.is_raised() {
            Err(ModelError::Interrupted)
        } else {
            Ok(())
        }
    }
}

/// Shares a flag the caller already owns (e.g. one raised by a signal watcher).
impl From<Arc<AtomicBool>> for Interrupt {
    fn from(flag: Arc<AtomicBool>) -> Self {
        Self(flag)
    }
}
