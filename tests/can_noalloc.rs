//! The hot path allocates nothing: encode, decode and counter supervision run
//! under a counting global allocator and must not touch it.

use proxgrip::can::codec::{DriveStatus, MotorFeedback};
use proxgrip::can::{Codec, DecodeStats, E2eMonitor, Finger, Message};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` above with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn encode_decode_do_not_allocate() {
    let codec = Codec::new(0x100, 2);
    let mut e2e = E2eMonitor::new();
    let mut stats = DecodeStats::default();
    let before = ALLOCS.load(Ordering::Relaxed);
    for i in 0..10_000u32 {
        let msg = Message::MotorFeedback(
            Finger::Left,
            MotorFeedback {
                position: f64::from(i) * 1e-5,
                velocity: -0.5,
                status: DriveStatus::default(),
            },
        );
        // Skip a counter now and then, and corrupt a frame, to cover the error paths.
        let counter = (i + i / 100) as u8;
        let mut frame = codec.encode(&msg, counter).unwrap();
        if i % 97 == 0 {
            frame.data_mut()[2] ^= 4;
        }
        let r = codec.decode_checked(&frame, &mut e2e);
        stats.record(&r);
    }
    let after = ALLOCS.load(Ordering::Relaxed);
    assert_eq!(after - before, 0, "hot path allocated");
    assert!(stats.ok > 9_000 && stats.checksum > 0 && stats.lost > 0);
}
