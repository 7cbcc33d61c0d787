//! Process settings that only take effect when a process starts, set by re-executing once.
//!
//! - **The glibc heap.** glibc hands every freed buffer over its mmap threshold back to the
//!   kernel, so each intermediate tensor of a request is fresh memory that is page-faulted in
//!   and zeroed again; with [`MALLOC_TUNABLES`] the heap keeps them for reuse. glibc reads
//!   `GLIBC_TUNABLES` only at start.
//! - **candle's element-wise thread pool.** Its workers spin 25 000 rounds after each
//!   operation before they sleep. On a 2-core machine, with gemm's two threads also there,
//!   that spinning takes a core from the thread that has the next operation to run. candle
//!   reads `CANDLE_BARRIER_POOL_SPIN_LIMIT` when the pool starts.
//! - **No element-wise pool workers.** The model's heavy kernels run on rayon's pool; a
//!   second pool of candle's for the element-wise ops left between them (adds, copies)
//!   had more threads than cores competing with rayon's. With `CANDLE_NUM_THREADS=1` those
//!   ops run on the calling thread alone (and the spin limit above has no worker to act on
//!   unless the user chose more threads).
//! - **The thread count.** Unless `RAYON_NUM_THREADS` is set, candle works out its thread
//!   count again for every matrix product, reading `/proc/cpuinfo` each time (about 180
//!   times per 320x240 request). Setting it to the count candle would choose (one per physical
//!   core) makes that one read at start; the kernels' own rayon pool takes the same count.
//!
//! docs/measurements.md has the runs that measured these settings.
//!
//! Re-executing (same pid, so supervisors and signals are unaffected) avoids an `unsafe` call
//! to `mallopt`. A variable the user set is kept as it is.

/// Buffers up to 32 MiB come from the heap (glibc before 2.35 refuses a larger mmap
/// threshold, and then setting the trim threshold would pin the threshold at 128 KiB); the
/// heap is trimmed only past 1 GiB free. No tensor of a 320x240 request with the embedded
/// model is larger than 32 MiB (docs/measurements.md, "The glibc heap").
pub const MALLOC_TUNABLES: &str =
    "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824";

/// candle's pool workers sleep at once after each operation.
pub const CANDLE_SPIN: (&str, &str) = ("CANDLE_BARRIER_POOL_SPIN_LIMIT", "0");

/// candle's element-wise ops on the calling thread, without pool workers.
pub const CANDLE_THREADS: (&str, &str) = ("CANDLE_NUM_THREADS", "1");

/// The variable both candle and rayon read their thread count from.
pub const THREADS_VAR: &str = "RAYON_NUM_THREADS";

/// Set on the re-executed process, so it never re-executes again, even where the loader
/// drops `GLIBC_TUNABLES` (setuid binaries).
const REEXECUTED: &str = "DIDSEE_TUNED";

/// `GLIBC_TUNABLES` with [`MALLOC_TUNABLES`] added, or `None` to leave it: the user's value
/// sets a threshold itself, is not text, or this is not glibc.
fn glibc_tunables() -> Option<String> {
    if !cfg!(all(target_os = "linux", target_env = "gnu")) {
        return None;
    }
    match std::env::var("GLIBC_TUNABLES") {
        Err(std::env::VarError::NotPresent) => Some(MALLOC_TUNABLES.to_string()),
        Ok(user) if user.is_empty() => Some(MALLOC_TUNABLES.to_string()),
        Ok(user)
            if !user.contains("glibc.malloc.mmap_threshold")
                && !user.contains("glibc.malloc.trim_threshold") =>
        {
            Some(format!("{user}:{MALLOC_TUNABLES}"))
        }
        _ => None,
    }
}

/// Re-executes this binary with the settings above, where the environment does not already
/// have them. Returns only when it did not re-execute: nothing to set, it already did, or
/// `exec` failed (then it runs on as it is).
pub fn reexec_tuned() {
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        if std::env::var_os(REEXECUTED).is_some() {
            return;
        }
        let mut set: Vec<(&str, String)> = Vec::new();
        if let Some(t) = glibc_tunables() {
            set.push(("GLIBC_TUNABLES", t));
        }
        for (var, value) in [CANDLE_SPIN, CANDLE_THREADS] {
            if std::env::var_os(var).is_none() {
                set.push((var, value.to_string()));
            }
        }
        if std::env::var_os(THREADS_VAR).is_none() {
            let threads = candle_core::utils::get_num_threads();
            set.push((THREADS_VAR, threads.to_string()));
        }
        if set.is_empty() {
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
        let err = cmd.args(args).envs(set).env(REEXECUTED, "1").exec();
        eprintln!("didsee: warning: could not re-execute with its heap and thread settings ({err}); running with the defaults");
    }
}
