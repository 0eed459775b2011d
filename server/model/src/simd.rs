//! Runs the derivative code compiled for AVX2 when the CPU has it.
//!
//! A [`crate::Dual`] carries nine derivative lanes, and every operation on it is a loop over
//! them. Compiled for the x86-64 baseline (SSE2) such a loop takes two lanes an instruction;
//! for AVX2 it takes four. Building the whole program for AVX2 would make the binary fail on
//! older CPUs, so the hot functions ([`crate::Model::derivative`] and
//! [`crate::Model::derivative_vjp`] on duals) are compiled twice and chosen here at run time.
//! Both copies do the same IEEE operations in the same order (Rust never fuses a multiply and
//! an add on its own), so their results are equal to the bit; `tests::the_avx2_copies_give_the_baseline_s_numbers_to_the_bit` checks
//! it. Measured in docs/decisions/kkt-solver.md ("Vector units").

/// Whether the AVX2 copies are to be used: the CPU has AVX2 (and a test has not asked for
/// the baseline).
#[inline(always)]
pub fn use_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && !baseline_forced()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Defines `pub fn $name` that calls `$inlined` (an `#[inline(always)]` method of
/// [`crate::Model`]) through a copy compiled for AVX2 when [`use_avx2`] and the scalar type
/// gains from it ([`crate::Scalar::WIDE`]).
macro_rules! dispatch {
    (
        $(#[$doc:meta])*
        pub fn $name:ident / $avx2:ident = $inlined:ident <T> ( $($arg:ident : $ty:ty),* ) -> $ret:ty
    ) => {
        $(#[$doc])*
        pub fn $name<T: Scalar>(&self, $($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            if T::WIDE && crate::simd::use_avx2() {
                // SAFETY: the CPU has AVX2 (`use_avx2`).
                return unsafe { self.$avx2($($arg),*) };
            }
            self.$inlined($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        unsafe fn $avx2<T: Scalar>(&self, $($arg: $ty),*) -> $ret {
            self.$inlined($($arg),*)
        }
    };
}
pub(crate) use dispatch;

#[cfg(test)]
thread_local! {
    static BASELINE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

#[cfg(test)]
fn baseline_forced() -> bool {
    BASELINE.with(|b| b.get())
}

#[cfg(not(test))]
#[inline(always)]
fn baseline_forced() -> bool {
    false
}

/// Runs `f` with the baseline copies (tests only).
#[cfg(test)]
pub(crate) fn with_baseline<R>(f: impl FnOnce() -> R) -> R {
    BASELINE.with(|b| b.set(true));
    let r = f();
    BASELINE.with(|b| b.set(false));
    r
}
