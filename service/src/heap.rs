//! A heap that keeps freed memory, for glibc.
//!
//! glibc hands every freed buffer over its mmap threshold back to the kernel, so each
//! intermediate tensor of a request is fresh memory that is page-faulted in and zeroed again.
//! `perf stat` of `didsee bench model` counted ~165 000 page faults for 9 requests and spent
//! about 14 % more CPU time than with the tunables below (see README, "Measured"). glibc reads
//! `GLIBC_TUNABLES` only when a process starts, so the binary re-executes itself once with it
//! set: no `unsafe` `mallopt` call is needed, and the process keeps its pid (supervisors and
//! signals are unaffected).

/// Buffers up to 256 MiB come from the heap; the heap is trimmed only past 1 GiB free.
pub const MALLOC_TUNABLES: &str =
    "glibc.malloc.mmap_threshold=268435456:glibc.malloc.trim_threshold=1073741824";

/// Re-executes this binary with [`MALLOC_TUNABLES`], unless `GLIBC_TUNABLES` is already set
/// (by the user, or by the first execution). Returns only when it did not re-execute: it is
/// not glibc, the variable is set, or `exec` failed (then it runs on with glibc's defaults).
pub fn reexec_with_malloc_tunables() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        use std::os::unix::process::CommandExt;
        if std::env::var_os("GLIBC_TUNABLES").is_some() {
            return;
        }
        let Ok(exe) = std::env::current_exe() else {
            return;
        };
        let mut args = std::env::args_os();
        let mut cmd = std::process::Command::new(exe);
        if let Some(arg0) = args.next() {
            cmd.arg0(arg0);
        }
        let err = cmd.args(args).env("GLIBC_TUNABLES", MALLOC_TUNABLES).exec();
        eprintln!("didsee: warning: could not re-execute with GLIBC_TUNABLES ({err}); running with glibc's default heap");
    }
}
