//! The instruction-set layer: the [`Simd`] vector trait, its tokens ([`Portable`], and on
//! x86-64 `Avx2` and `Avx512`), the vector math the kernels share ([`exp`], [`activate`],
//! partial loads and stores), and the [`dispatch!`](crate::simd::dispatch) macro that compiles a
//! kernel written once against [`Simd`] for every tier and picks the tier at run time.
//!
//! A token is a zero-sized value whose existence proves that the CPU runs its tier: the x86
//! tokens are constructed only inside functions compiled with the tier's target features, and
//! [`dispatch!`](crate::simd::dispatch) calls those functions only after detecting the features.
#![expect(
    unsafe_code,
    reason = "SIMD intrinsics, unaligned vector loads/stores and target-feature entry points"
)]

#[cfg(target_arch = "x86_64")]
mod x86;

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::{Avx2, Avx512};

/// A vector instruction set: a zero-sized token whose existence proves the ISA is usable.
pub(crate) trait Simd: Copy {
    /// f32 lanes per vector.
    const LANES: usize;
    /// One vector of `LANES` f32.
    type V: Copy;
    fn splat(self, x: f32) -> Self::V;
    /// # Safety
    /// `p` must be valid for reading `LANES` f32 (no alignment needed).
    unsafe fn load(self, p: *const f32) -> Self::V;
    /// # Safety
    /// `p` must be valid for writing `LANES` f32 (no alignment needed).
    unsafe fn store(self, p: *mut f32, v: Self::V);
    fn add(self, a: Self::V, b: Self::V) -> Self::V;
    fn sub(self, a: Self::V, b: Self::V) -> Self::V;
    fn mul(self, a: Self::V, b: Self::V) -> Self::V;
    fn div(self, a: Self::V, b: Self::V) -> Self::V;
    fn max(self, a: Self::V, b: Self::V) -> Self::V;
    fn min(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a * b + c`, fused.
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// Round to nearest integer (ties to even).
    fn round(self, a: Self::V) -> Self::V;
    /// `2^n` for integral `n` in `-126..=127`.
    fn pow2i(self, n: Self::V) -> Self::V;
    /// The largest lane.
    fn hmax(self, a: Self::V) -> f32;
    /// The sum of the lanes.
    fn hsum(self, a: Self::V) -> f32 {
        let mut tmp = [0f32; 16];
        // SAFETY: `tmp` holds 16 >= LANES values.
        unsafe { self.store(tmp.as_mut_ptr(), a) };
        tmp[..Self::LANES].iter().sum()
    }
    /// Bit `i` set where lane `i` equals `x`.
    fn eq_mask(self, a: Self::V, x: f32) -> u32;
    /// Round toward negative infinity (exact for |x| < 2^23; larger values are integers).
    fn floor(self, a: Self::V) -> Self::V;
    /// `a` with the lanes whose bit is set in `mask` replaced by `x`.
    fn set_lanes(self, a: Self::V, mask: u32, x: f32) -> Self::V;
    /// `acc + x` in the lanes where `a == b`, `acc` (unchanged, bit for bit) elsewhere.
    fn add_where_eq(self, acc: Self::V, a: Self::V, b: Self::V, x: Self::V) -> Self::V;
}

/// The portable tier: 8-lane arrays the compiler vectorises for the baseline target.
#[derive(Clone, Copy)]
pub(crate) struct Portable;

impl Simd for Portable {
    const LANES: usize = 8;
    type V = [f32; 8];
    #[inline(always)]
    fn splat(self, x: f32) -> Self::V {
        [x; 8]
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> Self::V {
        // SAFETY: the caller guarantees 8 readable f32 at `p`; read_unaligned needs no alignment.
        unsafe { p.cast::<[f32; 8]>().read_unaligned() }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: Self::V) {
        // SAFETY: the caller guarantees 8 writable f32 at `p`.
        unsafe { p.cast::<[f32; 8]>().write_unaligned(v) }
    }
    #[inline(always)]
    fn add(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] + b[i])
    }
    #[inline(always)]
    fn sub(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] - b[i])
    }
    #[inline(always)]
    fn mul(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] * b[i])
    }
    #[inline(always)]
    fn div(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] / b[i])
    }
    #[inline(always)]
    fn max(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| if a[i] > b[i] { a[i] } else { b[i] })
    }
    #[inline(always)]
    fn min(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| if a[i] < b[i] { a[i] } else { b[i] })
    }
    #[inline(always)]
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V {
        // Separate multiply and add: the baseline target has no FMA instruction, and
        // `f32::mul_add` would become a slow library call there.
        std::array::from_fn(|i| a[i] * b[i] + c[i])
    }
    #[inline(always)]
    fn round(self, a: Self::V) -> Self::V {
        // Adding and subtracting 1.5 * 2^23 rounds to nearest-even for |x| < 2^22 (all that
        // `exp` needs) without a libm call on the baseline target.
        const MAGIC: f32 = 12_582_912.0;
        std::array::from_fn(|i| (a[i] + MAGIC) - MAGIC)
    }
    #[inline(always)]
    fn pow2i(self, n: Self::V) -> Self::V {
        std::array::from_fn(|i| f32::from_bits((((n[i] as i32) + 127) as u32) << 23))
    }
    #[inline(always)]
    fn hmax(self, a: Self::V) -> f32 {
        a.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    }
    #[inline(always)]
    fn eq_mask(self, a: Self::V, x: f32) -> u32 {
        a.iter()
            .enumerate()
            .fold(0, |m, (i, &v)| m | (u32::from(v == x) << i))
    }
    #[inline(always)]
    fn floor(self, a: Self::V) -> Self::V {
        // Truncate, then step down where that rounded up (no libm call on the baseline
        // target); |x| >= 2^23 is already integral and kept as is.
        std::array::from_fn(|i| {
            let x = a[i];
            if x.abs() >= 8_388_608.0 || x.is_nan() {
                return x;
            }
            let t = x as i32 as f32;
            if t > x { t - 1.0 } else { t }
        })
    }
    #[inline(always)]
    fn set_lanes(self, a: Self::V, mask: u32, x: f32) -> Self::V {
        std::array::from_fn(|i| if mask >> i & 1 != 0 { x } else { a[i] })
    }
    #[inline(always)]
    fn add_where_eq(self, acc: Self::V, a: Self::V, b: Self::V, x: Self::V) -> Self::V {
        std::array::from_fn(|i| if a[i] == b[i] { acc[i] + x[i] } else { acc[i] })
    }
}

/// Activation applied in a convolution's epilogue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Act {
    None,
    Relu,
    Sigmoid,
    Tanh,
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// `exp(x)`, Cephes-style: range reduction by `ln 2`, degree-5 polynomial, input clamped to
/// `[-87.3, 88.3]` (about 2 ulp in that range).
#[inline(always)]
pub(crate) fn exp<S: Simd>(s: S, x: S::V) -> S::V {
    let x = s.min(s.max(x, s.splat(-87.3)), s.splat(88.3));
    let n = s.round(s.mul(x, s.splat(LOG2E)));
    let r = s.fma(n, s.splat(-LN2_HI), x);
    let r = s.fma(n, s.splat(-LN2_LO), r);
    let mut p = s.splat(1.987_569_1e-4);
    p = s.fma(p, r, s.splat(1.398_199_9e-3));
    p = s.fma(p, r, s.splat(8.333_452e-3));
    p = s.fma(p, r, s.splat(4.166_579_6e-2));
    p = s.fma(p, r, s.splat(1.666_666_5e-1));
    p = s.fma(p, r, s.splat(0.5));
    let r2 = s.mul(r, r);
    let y = s.fma(p, r2, s.add(r, s.splat(1.0)));
    s.mul(y, s.pow2i(n))
}

/// `act` applied to every lane of `v`.
#[inline(always)]
pub(crate) fn activate<S: Simd>(s: S, act: Act, v: S::V) -> S::V {
    match act {
        Act::None => v,
        Act::Relu => s.max(v, s.splat(0.0)),
        Act::Sigmoid => {
            let e = exp(s, s.sub(s.splat(0.0), v));
            s.div(s.splat(1.0), s.add(s.splat(1.0), e))
        }
        Act::Tanh => {
            let e = exp(s, s.add(v, v));
            s.sub(s.splat(1.0), s.div(s.splat(2.0), s.add(s.splat(1.0), e)))
        }
    }
}

/// Loads `n <= LANES` f32 from `p`, zero-filling the rest.
///
/// # Safety
/// `p` must be valid for reading `n` f32.
#[inline(always)]
pub(crate) unsafe fn load_partial<S: Simd>(s: S, p: *const f32, n: usize) -> S::V {
    let mut tmp = [0f32; 16];
    // SAFETY: `n <= LANES <= 16` values are readable at `p` (caller), `tmp` holds 16.
    unsafe {
        std::ptr::copy_nonoverlapping(p, tmp.as_mut_ptr(), n.min(S::LANES));
        s.load(tmp.as_ptr())
    }
}

/// Stores the first `n <= LANES` lanes of `v` at `p`.
///
/// # Safety
/// `p` must be valid for writing `n` f32.
#[inline(always)]
pub(crate) unsafe fn store_partial<S: Simd>(s: S, p: *mut f32, v: S::V, n: usize) {
    let mut tmp = [0f32; 16];
    // SAFETY: `tmp` holds 16 >= LANES values; `n` values are writable at `p` (caller).
    unsafe {
        s.store(tmp.as_mut_ptr(), v);
        std::ptr::copy_nonoverlapping(tmp.as_ptr(), p, n.min(S::LANES));
    }
}

/// Compiles one kernel family for every tier and picks the tier at run time.
///
/// `dispatch!(vis fn name(arg: Type, ...) -> Ret = body);` defines
/// `vis fn name(isa: Isa) -> fn(Type, ...) -> Ret`, the entry point of `isa`: a function that
/// runs `body(token, arg, ...)` with `isa`'s token, compiled with `isa`'s target features
/// (`avx2,fma` for [`Isa::Avx2Fma`](crate::Isa::Avx2Fma), `avx512f` for
/// [`Isa::Avx512`](crate::Isa::Avx512)). Where this CPU lacks `isa`, and for
/// [`Isa::Scalar`](crate::Isa::Scalar), it returns the portable entry point ([`Portable`],
/// compiled for the baseline target). `body` is a function taking the token first (generic over
/// the token, or a trait method with the token as `self`) and should be `#[inline(always)]`, so
/// that it compiles into each entry point.
///
/// `dispatch!(... = unsafe body, after job.check(...));` is the form for an `unsafe fn` body
/// whose contract is that the job's check passed: each entry point runs the check (an
/// expression over the arguments that panics on a bad job), then the body.
///
/// `dispatch!(... = body, also ["feature", ...]);` adds a second compilation of each x86 tier
/// with the extra target features, returned where the CPU has all of them.
macro_rules! dispatch {
    (
        $(#[$attr:meta])*
        $vis:vis fn $name:ident $params:tt $(-> $ret:ty)? = unsafe $body:path,
        after $check:expr $(,)?
    ) => {
        $crate::simd::dispatch!(
            @family [$(#[$attr])*] [$vis] $name $params [$(-> $ret)?] [$check] [] $body
        );
    };
    (
        $(#[$attr:meta])*
        $vis:vis fn $name:ident $params:tt $(-> $ret:ty)? = $body:path $(, also $extra:tt)? $(,)?
    ) => {
        $crate::simd::dispatch!(
            @family [$(#[$attr])*] [$vis] $name $params [$(-> $ret)?] [] [$($extra)?] $body
        );
    };
    (
        @family [$($attr:tt)*] [$vis:vis] $name:ident $params:tt $ret:tt $check:tt
        [$($extra:tt)?] $body:path
    ) => {
        $($attr)*
        $vis fn $name(isa: $crate::Isa) -> $crate::simd::dispatch!(@pointer $params $ret) {
            #[cfg(target_arch = "x86_64")]
            if isa.is_available() {
                $(
                    if $crate::simd::dispatch!(@detected $extra) {
                        match isa {
                            $crate::Isa::Avx512 => {
                                return $crate::simd::dispatch!(
                                    @entry Avx512 "avx512f" $extra $params $ret $check $body
                                );
                            }
                            $crate::Isa::Avx2Fma => {
                                return $crate::simd::dispatch!(
                                    @entry Avx2 "avx2,fma" $extra $params $ret $check $body
                                );
                            }
                            $crate::Isa::Scalar => {}
                        }
                    }
                )?
                match isa {
                    $crate::Isa::Avx512 => {
                        return $crate::simd::dispatch!(
                            @entry Avx512 "avx512f" [] $params $ret $check $body
                        );
                    }
                    $crate::Isa::Avx2Fma => {
                        return $crate::simd::dispatch!(
                            @entry Avx2 "avx2,fma" [] $params $ret $check $body
                        );
                    }
                    $crate::Isa::Scalar => {}
                }
            }
            #[cfg(not(target_arch = "x86_64"))]
            let _ = isa;
            $crate::simd::dispatch!(@portable $params $ret $check $body)
        }
    };
    (@pointer ($($arg:ident: $ty:ty),* $(,)?) [$($ret:tt)*]) => {
        fn($($ty),*) $($ret)*
    };
    (@detected [$($feature:tt),+ $(,)?]) => {
        $(::std::arch::is_x86_feature_detected!($feature))&&+
    };
    (@call $token:expr, $body:path, ($($arg:ident: $ty:ty),* $(,)?), []) => {
        $body($token, $($arg),*)
    };
    (@call $token:expr, $body:path, ($($arg:ident: $ty:ty),* $(,)?), [$check:expr]) => {{
        $check;
        // SAFETY: the check just passed, which is the whole contract of the family's body.
        unsafe { $body($token, $($arg),*) }
    }};
    (@portable ($($arg:ident: $ty:ty),* $(,)?) [$($ret:tt)*] $check:tt $body:path) => {{
        fn portable($($arg: $ty),*) $($ret)* {
            $crate::simd::dispatch!(
                @call $crate::simd::Portable, $body, ($($arg: $ty),*), $check
            )
        }
        portable
    }};
    (
        @entry $token:ident $feature:tt [$($extra:tt),* $(,)?]
        ($($arg:ident: $ty:ty),* $(,)?) [$($ret:tt)*] $check:tt $body:path
    ) => {{
        #[target_feature(enable = $feature)]
        $(#[target_feature(enable = $extra)])*
        fn compiled($($arg: $ty),*) $($ret)* {
            $crate::simd::dispatch!(
                @call $crate::simd::$token::new(), $body, ($($arg: $ty),*), $check
            )
        }
        #[expect(
            unsafe_code,
            reason = "calls a target-feature function after detecting its features"
        )]
        fn entry($($arg: $ty),*) $($ret)* {
            // SAFETY: `entry` is returned only after detecting every target feature
            // `compiled` is compiled with (the tier's and the extra ones).
            unsafe { compiled($($arg),*) }
        }
        entry
    }};
}

pub(crate) use dispatch;
