//! Up-front check that the shared-memory filesystem can hold the daemon's segments.
//!
//! iceoryx2 segments are sparse: creating them succeeds on a too-small /dev/shm and the first
//! write then kills the process with SIGBUS. Checking free space first turns that into a message.

use std::path::Path;

use didsee_proto::{DepthEncoding, RequestLayout, ResponseLayout};

/// Bytes the daemon and its clients touch in the worst case at `width` x `height`: one request
/// and one full response (class map and points) in flight per client, twice for pipelining.
pub fn bytes_needed(max_clients: usize, width: usize, height: usize) -> u64 {
    let request = RequestLayout::new(width, height, DepthEncoding::F32Metres).total_len;
    let response = ResponseLayout::largest(width, height).total_len;
    (max_clients.max(1) * 2 * (request + response)) as u64
}

pub fn free_bytes(dir: &Path) -> Result<u64, String> {
    let s = nix::sys::statvfs::statvfs(dir)
        .map_err(|e| format!("cannot stat {}: {e}", dir.display()))?;
    Ok(s.blocks_available() as u64 * s.fragment_size() as u64)
}

/// `Err` with the sizes and the fix when `dir` has less than `needed` bytes free.
pub fn check(dir: &Path, needed: u64) -> Result<u64, String> {
    let free = free_bytes(dir)?;
    if free < needed {
        return Err(format!(
            "{} has {} MiB free but the daemon needs about {} MiB for its shared-memory segments \
             (a smaller --max-frame or fewer --max-clients needs less); enlarge it, e.g. \
             `mount -o remount,size=2G {}` \
             or docker's --shm-size=2g",
            dir.display(),
            free >> 20,
            needed.div_ceil(1 << 20),
            dir.display()
        ));
    }
    Ok(free)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reports_a_too_small_filesystem_with_the_numbers() {
        let dir = std::env::temp_dir();
        let free = free_bytes(&dir).unwrap();
        assert!(check(&dir, 1).is_ok());
        let e = check(&dir, free + (1 << 40)).unwrap_err();
        assert!(
            e.contains("MiB free") && e.contains("--max-clients") && e.contains("--max-frame"),
            "{e}"
        );
    }

    #[test]
    fn need_grows_with_clients_and_size() {
        assert!(bytes_needed(8, 640, 480) > bytes_needed(1, 640, 480));
        // Response: depth 4 B, class map at 64, points at 128 (12 B), source map at 192 (1 B).
        assert_eq!(bytes_needed(1, 1, 1), 2 * ((64 + 4) + (192 + 1)));
    }
}
