//! What the integration tests share.

/// One `#[test]` per ISA tier for each `fn name(isa: Isa)` listed: a module `name` with the
/// tests `portable`, `avx2` and `avx512`, each running `name` on its tier, or, where this CPU
/// lacks the tier, printing that it skipped it and passing.
macro_rules! per_isa {
    ($($name:ident),+ $(,)?) => {
        $(
            mod $name {
                use scv_kernels::Isa;

                fn on(isa: Isa) {
                    if isa.is_available() {
                        super::$name(isa);
                    } else {
                        eprintln!("SKIPPED: ISA {isa} is not available on this CPU");
                    }
                }

                #[test]
                fn portable() {
                    on(Isa::Scalar);
                }

                #[test]
                fn avx2() {
                    on(Isa::Avx2Fma);
                }

                #[test]
                fn avx512() {
                    on(Isa::Avx512);
                }
            }
        )+
    };
}

pub(crate) use per_isa;
