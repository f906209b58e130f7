//! Which code path libtorch's bundled Intel MKL takes on this CPU.
//!
//! The PyTorch wheels link Intel MKL for dense products (`sgemm` behind
//! every `Linear`). MKL picks its kernels by CPU *vendor* first: on a
//! non-Intel x86-64 CPU (AMD EPYC here) it runs a generic kernel even where
//! the CPU has AVX-512, and only asks the instruction set on a CPU that
//! MKL's `mkl_serv_intel_cpu_true` calls Intel. libtorch_cpu.so calls that
//! function through its procedure linkage table, so a definition in the
//! executable takes its place. This module is that definition: it answers
//! "yes" on every x86-64 CPU, and MKL then selects by the CPU's
//! instructions, as it does on Intel. On this project's 2-core AMD VM that
//! made a 3840×128→384 linear take 0.41 of the time and a training step
//! 0.76 (docs/benchmarks.md).
//!
//! `ADAWAM_MKL_VENDOR_CHECK=1` in the environment restores MKL's own
//! answer (Intel or not, by `cpuid`), for whoever wants MKL's stock
//! behaviour or its exact numerics. Both answers give results equal to
//! rounding: the kernels differ in how they block and vectorize a sum.

use std::os::raw::c_int;

/// The environment variable that restores MKL's own vendor check.
pub const VENDOR_CHECK_ENV: &str = "ADAWAM_MKL_VENDOR_CHECK";

/// How MKL's code path is chosen in this process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MklDispatch {
    /// This libtorch was built without MKL: nothing asks.
    NoMkl,
    /// An Intel CPU, or not x86-64: MKL's own choice; nothing changes.
    Native,
    /// A non-Intel x86-64 CPU, told it is Intel: MKL selects its kernels by
    /// the CPU's instruction set (AVX-512 where the CPU has it).
    ByInstructionSet,
    /// A non-Intel x86-64 CPU with [`VENDOR_CHECK_ENV`] set: MKL's generic
    /// kernels, as the wheels ship them.
    VendorCheck,
}

impl MklDispatch {
    /// This process's dispatch: the CPU's vendor and [`VENDOR_CHECK_ENV`]
    /// as they were at the first call; the answer is fixed for the life of
    /// the process, so every kernel MKL selects, and every log line, agree.
    pub fn current() -> MklDispatch {
        static CURRENT: std::sync::OnceLock<MklDispatch> = std::sync::OnceLock::new();
        *CURRENT.get_or_init(|| {
            Self::decide(
                tch::utils::has_mkl(),
                cpu_vendor_is_intel(),
                std::env::var(VENDOR_CHECK_ENV).ok().as_deref(),
            )
        })
    }

    /// The dispatch for a libtorch with or without MKL, a CPU (Intel or
    /// not) and a value of [`VENDOR_CHECK_ENV`]: any value but empty, `0`
    /// or `false` keeps the vendor check.
    pub fn decide(has_mkl: bool, intel: bool, vendor_check: Option<&str>) -> MklDispatch {
        let keep = vendor_check.is_some_and(|v| !matches!(v.trim(), "" | "0" | "false"));
        match (has_mkl, intel, keep) {
            (false, _, _) => MklDispatch::NoMkl,
            (true, true, _) => MklDispatch::Native,
            (true, false, false) => MklDispatch::ByInstructionSet,
            (true, false, true) => MklDispatch::VendorCheck,
        }
    }

    /// Whether MKL is told it runs on Intel (without MKL nobody asks; the
    /// answer is then `false`, the vendor check's on a CPU we do not know).
    pub fn says_intel(self) -> bool {
        matches!(self, MklDispatch::Native | MklDispatch::ByInstructionSet)
    }

    /// One line for a log: what MKL does here and why.
    pub fn describe(self) -> String {
        match self {
            MklDispatch::NoMkl => "MKL: not in this libtorch; nothing to choose".into(),
            MklDispatch::Native => "MKL: its own code path (an Intel CPU or not x86-64)".into(),
            MklDispatch::ByInstructionSet => format!(
                "MKL: kernels chosen by the CPU's instruction set on this non-Intel CPU ({VENDOR_CHECK_ENV}=1 restores MKL's generic path)"
            ),
            MklDispatch::VendorCheck => format!(
                "MKL: its generic path on this non-Intel CPU ({VENDOR_CHECK_ENV} is set)"
            ),
        }
    }
}

/// Whether `cpuid` names the vendor GenuineIntel (false off x86-64).
pub fn cpu_vendor_is_intel() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        let r = std::arch::x86_64::__cpuid(0);
        // The vendor string is EBX, EDX, ECX: "Genu" "ineI" "ntel".
        (r.ebx, r.edx, r.ecx) == (0x756e_6547, 0x4965_6e69, 0x6c65_746e)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// MKL's "is this an Intel CPU" query, answered by [`MklDispatch::current`].
/// Exported unmangled so that the dynamic linker binds libtorch's call to
/// it; it is a plain function with no unsafe code in its body.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
#[allow(unsafe_code)]
#[no_mangle]
pub extern "C" fn mkl_serv_intel_cpu_true() -> c_int {
    c_int::from(MklDispatch::current().says_intel())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_non_intel_cpu_is_overridden_and_the_variable_restores_the_check() {
        use MklDispatch::*;
        assert_eq!(MklDispatch::decide(true, true, None), Native);
        assert_eq!(MklDispatch::decide(true, true, Some("1")), Native);
        assert_eq!(MklDispatch::decide(true, false, None), ByInstructionSet);
        for off in ["", "0", "false", " 0 "] {
            let d = MklDispatch::decide(true, false, Some(off));
            assert_eq!(d, ByInstructionSet, "{off:?}");
        }
        for on in ["1", "true", "yes"] {
            let d = MklDispatch::decide(true, false, Some(on));
            assert_eq!(d, VendorCheck, "{on:?}");
        }
        for intel in [true, false] {
            assert_eq!(MklDispatch::decide(false, intel, None), NoMkl);
        }
        assert!(Native.says_intel());
        assert!(ByInstructionSet.says_intel());
        assert!(!VendorCheck.says_intel());
        assert!(!NoMkl.says_intel());
    }

    /// The exported answer is what `current` decides, and this test binary
    /// (linked against libtorch as the server and the trainer are) exports
    /// it in its dynamic symbol table, defined, so that the dynamic linker
    /// binds libtorch's call to it. A build whose linker drops the symbol,
    /// or leaves it undefined, fails here.
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    #[test]
    fn this_executable_exports_the_query_that_libtorch_calls() {
        // This project's libtorch on x86-64 (the PyTorch wheel) has MKL.
        assert!(tch::utils::has_mkl());
        assert_eq!(
            mkl_serv_intel_cpu_true(),
            c_int::from(MklDispatch::current().says_intel())
        );
        let exe = std::env::current_exe().unwrap();
        let out = std::process::Command::new("readelf")
            .args(["--dyn-syms", "--wide"])
            .arg(&exe)
            .output()
            .unwrap();
        assert!(out.status.success(), "readelf on {}", exe.display());
        let syms = String::from_utf8_lossy(&out.stdout);
        let line = syms
            .lines()
            .find(|l| l.split_whitespace().last() == Some("mkl_serv_intel_cpu_true"))
            .unwrap_or_else(|| panic!("{} does not export mkl_serv_intel_cpu_true", exe.display()));
        // Columns: Num Value Size Type Bind Vis Ndx Name; UND is an import.
        let cols: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(cols[3], "FUNC", "{line}");
        assert_ne!(cols[6], "UND", "{line}");
    }
}
