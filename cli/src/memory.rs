//! Handing freed heap memory back to the system between episodes.
//!
//! Every episode allocates and frees frame-sized buffers (an RGB, depth and instance
//! image is about 2.7 MB) on the worker threads. glibc's allocator raises its mmap
//! threshold after the first such buffer is freed, so later ones come from the
//! per-thread heaps, and a heap keeps the pages it grew to: a long eval's resident set
//! climbs for a few hundred episodes without a leak. `malloc_trim(0)` returns the free
//! pages of every arena (also those in the middle of a heap) to the system, so resident
//! memory follows what is live. Other allocators (musl, macOS) are left alone.

/// Returns freed heap pages to the system; `true` when some were returned.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
pub fn trim() -> bool {
    // SAFETY: `malloc_trim` takes no pointer, only the padding to keep at the top of the
    // main heap, and takes every arena's lock itself: it is safe to call from any thread at
    // any time.
    #[allow(unsafe_code)]
    let released = unsafe { libc::malloc_trim(0) };
    released != 0
}

/// Returns freed heap pages to the system; a no-op off glibc.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub fn trim() -> bool {
    false
}

/// What the allocator holds, summed over its arenas: bytes handed out and not freed
/// (`in_use`), and bytes it has from the system (heaps and mmapped blocks); `None` off
/// glibc. Their difference is memory freed but kept: fragmentation, not a leak.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
pub fn heap() -> Option<Heap> {
    // SAFETY: `mallinfo2` takes no argument and returns a plain struct by value; it takes
    // each arena's lock itself.
    #[allow(unsafe_code)]
    let m = unsafe { libc::mallinfo2() };
    Some(Heap { in_use_bytes: (m.uordblks + m.hblkhd) as u64, system_bytes: (m.arena + m.hblkhd) as u64 })
}

/// What the allocator holds; `None` off glibc.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub fn heap() -> Option<Heap> {
    None
}

/// The allocator's bytes (see [`heap`]).
#[derive(Debug, Clone, Copy)]
pub struct Heap {
    pub in_use_bytes: u64,
    pub system_bytes: u64,
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    #[test]
    fn freed_pages_in_the_middle_of_a_heap_go_back_and_live_buffers_stay() {
        // 64 KiB blocks stay below the mmap threshold, so they come from the heap; the last
        // one stays allocated, so the freed run is not at the heap's top, where `free` would
        // trim it by itself.
        let mut blocks: Vec<Vec<u8>> = (0..64).map(|k| vec![k as u8; 64 << 10]).collect();
        let keep = blocks.split_off(48);
        drop(std::hint::black_box(blocks));
        assert!(crate::memory::trim(), "nothing returned after freeing 3 MiB inside the heap");
        for (k, v) in keep.iter().enumerate() {
            assert!(v.iter().all(|&b| b == (48 + k) as u8), "block {k} changed");
        }
    }
}
