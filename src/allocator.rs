//! glibc malloc settings for a process that runs the model.
//!
//! Every pass allocates and frees activation and score buffers of a few MB to a few tens of MB. glibc serves
//! those from fresh mmaps (its threshold adapts only up to the sizes it has seen freed) and hands freed heap
//! tops back to the kernel, so each pass pays page faults and zeroing for memory it had a moment before:
//! about a tenth of a CPU call in `perf`. Raising both thresholds keeps that memory in the heap for reuse.
//! Measured on the small preset (ScoreCandidates N=8, 2 cores): README, "Performance".

/// Buffers up to this size come from the heap (glibc's own maximum for this setting on 64-bit targets).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD: i32 = 32 << 20;
/// Free memory at the top of the heap is returned to the kernel only beyond this.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_THRESHOLD: i32 = 1 << 30;

/// Applies the settings; call once, first thing in `main`. A no-op where the C library is not glibc.
pub fn tune() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
    }
}
