//! The precision a forward pass runs its matrix products in: f32 (the default) or bf16
//! ([`crate::bf16`], on CPUs with AVX512-BF16).
//!
//! A pass in bf16 is scoped like PyTorch's autocast: [`DidSee`](crate::DidSee) sets it for
//! the calling thread around its own forward pass, and the layers that own a matrix product
//! (im2col and 1x1 convolutions, linear layers) read it per call. Everything else (the
//! direct convolution tiles, GroupNorm, attention, the autoencoder's narrow layers) stays
//! f32, and a pass that records gradients always runs in f32.

use std::cell::Cell;

/// What `--dtype` selects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// Every product in f32.
    #[default]
    F32,
    /// Matrix products with bf16 operands and f32 sums.
    Bf16,
}

impl Precision {
    /// The values `--dtype` takes.
    pub const NAMES: &'static str = "f32, bf16";

    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "f32" => Some(Self::F32),
            "bf16" => Some(Self::Bf16),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        }
    }
}

thread_local! {
    static CURRENT: Cell<Precision> = const { Cell::new(Precision::F32) };
}

/// The precision of the pass running on this thread.
pub fn current() -> Precision {
    CURRENT.with(Cell::get)
}

/// Runs `f` with `precision` as this thread's, restoring the previous one afterwards (also
/// when `f` unwinds).
pub fn scoped<R>(precision: Precision, f: impl FnOnce() -> R) -> R {
    struct Restore(Precision);
    impl Drop for Restore {
        fn drop(&mut self) {
            CURRENT.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(CURRENT.with(|c| c.replace(precision)));
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scope_sets_the_precision_for_its_thread_only_and_restores_it() {
        assert_eq!(current(), Precision::F32);
        scoped(Precision::Bf16, || {
            assert_eq!(current(), Precision::Bf16);
            let other = std::thread::spawn(current).join().unwrap();
            assert_eq!(other, Precision::F32);
            scoped(Precision::F32, || assert_eq!(current(), Precision::F32));
            assert_eq!(current(), Precision::Bf16);
        });
        assert_eq!(current(), Precision::F32);
        assert_eq!(Precision::parse("bf16"), Some(Precision::Bf16));
        assert_eq!(Precision::parse("f16"), None);
    }
}
