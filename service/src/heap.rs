//! A heap that keeps freed memory, for glibc.
//!
//! glibc hands every freed buffer over its mmap threshold back to the kernel, so each
//! intermediate tensor of a request is fresh memory that is page-faulted in and zeroed again.
//! `perf stat` of `didsee bench model` counted ~165 000 page faults for 9 requests and spent
//! about 14 % more CPU time than with the tunables below (see README, "Measured"). glibc reads
//! `GLIBC_TUNABLES` only when a process starts, so the binary re-executes itself once with it
//! set: no `unsafe` `mallopt` call is needed, and the process keeps its pid (supervisors and
//! signals are unaffected).

/// Buffers up to 32 MiB come from the heap (glibc before 2.35 refuses a larger mmap
/// threshold, and then setting the trim threshold would pin the threshold at 128 KiB); the
/// heap is trimmed only past 1 GiB free. A 320x240 request with the embedded model faults
/// in as few pages with this as with a 256 MiB threshold (README), so none of its tensors is
/// that large.
pub const MALLOC_TUNABLES: &str =
    "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824";

/// Set on the re-executed process, so it never re-executes again, even where the loader
/// drops `GLIBC_TUNABLES` (setuid binaries).
const REEXECUTED: &str = "DIDSEE_HEAP_TUNED";

/// Re-executes this binary with [`MALLOC_TUNABLES`] added to `GLIBC_TUNABLES`. It does not
/// when it already did, or when the user's `GLIBC_TUNABLES` sets either threshold (their
/// choice stands). Returns only when it did not re-execute: not glibc, one of those cases, or
/// `exec` failed (then it runs on with glibc's defaults).
pub fn reexec_with_malloc_tunables() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        use std::os::unix::process::CommandExt;
        if std::env::var_os(REEXECUTED).is_some() {
            return;
        }
        let tunables = match std::env::var("GLIBC_TUNABLES") {
            Err(std::env::VarError::NotPresent) => MALLOC_TUNABLES.to_string(),
            Ok(user) if user.is_empty() => MALLOC_TUNABLES.to_string(),
            Ok(user)
                if !user.contains("glibc.malloc.mmap_threshold")
                    && !user.contains("glibc.malloc.trim_threshold") =>
            {
                format!("{user}:{MALLOC_TUNABLES}")
            }
            // The user's own thresholds, or a value that is not text: left as it is.
            _ => return,
        };
        let Ok(exe) = std::env::current_exe() else {
            return;
        };
        let mut args = std::env::args_os();
        let mut cmd = std::process::Command::new(exe);
        if let Some(arg0) = args.next() {
            cmd.arg0(arg0);
        }
        let err = cmd
            .args(args)
            .env("GLIBC_TUNABLES", tunables)
            .env(REEXECUTED, "1")
            .exec();
        eprintln!("didsee: warning: could not re-execute with GLIBC_TUNABLES ({err}); running with glibc's default heap");
    }
}
