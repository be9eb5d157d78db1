//! The wait-free hand-off of plans from the planner to the actor: a triple buffer. The writer
//! owns one slot (`back`), the reader one (`front`), the third is the middle; the writer
//! fills its slot and swaps it into the middle, the reader swaps the middle into its own slot
//! only when a fresh one is there. Neither side ever waits for the other and the reader never
//! sees a half-written value. The engine wraps each side in its own lock (the planner's and
//! the actor's scratch), which is what makes a side's slot exclusive to one caller at a time.

use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Set in `middle` when the writer published a slot the reader has not taken.
const FRESH: usize = 4;

pub struct TripleBuffer<T> {
    slots: [UnsafeCell<T>; 3],
    /// the middle slot's index, | FRESH when it holds a value the reader has not taken
    middle: AtomicUsize,
}

// SAFETY: slot `back` is touched only through the unique `Writer` (`&mut`), slot `front` only
// through the unique `Reader`, the middle slot by nobody; indices change hands through the
// `middle` atomic with acquire/release ordering, so a slot's contents are published before its
// index is. T must be Send to cross from the writer's thread to the reader's.
unsafe impl<T: Send> Sync for TripleBuffer<T> {}

/// The writer's side: its slot index.
pub struct Writer {
    back: usize,
}

/// The reader's side: its slot index.
pub struct Reader {
    front: usize,
}

impl<T> TripleBuffer<T> {
    /// Three slots, the writer's (0), the middle (1) and the reader's (2); nothing fresh.
    pub fn new(slots: [T; 3]) -> (TripleBuffer<T>, Writer, Reader) {
        let [a, b, c] = slots;
        (
            TripleBuffer { slots: [UnsafeCell::new(a), UnsafeCell::new(b), UnsafeCell::new(c)], middle: AtomicUsize::new(1) },
            Writer { back: 0 },
            Reader { front: 2 },
        )
    }

    /// The writer's slot, to fill.
    pub fn back<'s>(&'s self, w: &'s mut Writer) -> &'s mut T {
        // SAFETY: `back` is owned by the unique Writer, borrowed mutably for the result's lifetime.
        unsafe { &mut *self.slots[w.back].get() }
    }

    /// Publishes the writer's slot; the writer continues in the slot that was the middle.
    pub fn publish(&self, w: &mut Writer) {
        let prev = self.middle.swap(w.back | FRESH, Ordering::AcqRel);
        w.back = prev & 3;
    }

    /// Takes the newest published slot if one is fresh, then returns the reader's slot.
    pub fn front<'s>(&'s self, r: &'s mut Reader) -> &'s T {
        if self.middle.load(Ordering::Acquire) & FRESH != 0 {
            let prev = self.middle.swap(r.front, Ordering::AcqRel);
            r.front = prev & 3;
        }
        // SAFETY: `front` is owned by the unique Reader, borrowed for the result's lifetime.
        unsafe { &*self.slots[r.front].get() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reader_sees_the_newest_published_value_only() {
        let (tb, mut w, mut r) = TripleBuffer::new([0u64, 0, 0]);
        assert_eq!(*tb.front(&mut r), 0);
        *tb.back(&mut w) = 1;
        assert_eq!(*tb.front(&mut r), 0, "not published yet");
        tb.publish(&mut w);
        *tb.back(&mut w) = 2;
        assert_eq!(*tb.front(&mut r), 1);
        tb.publish(&mut w);
        *tb.back(&mut w) = 3;
        tb.publish(&mut w);
        assert_eq!(*tb.front(&mut r), 3, "the newest of two publications");
        assert_eq!(*tb.front(&mut r), 3, "nothing fresh: the same slot");
    }

    #[test]
    fn a_writer_and_a_reader_on_two_threads_never_tear() {
        let (tb, mut w, mut r) = TripleBuffer::new([[0u64; 16]; 3]);
        std::thread::scope(|s| {
            let tb = &tb;
            s.spawn(move || {
                for v in 1..=20_000u64 {
                    *tb.back(&mut w) = [v; 16];
                    tb.publish(&mut w);
                }
            });
            let mut last = 0;
            while last < 20_000 {
                let x = *tb.front(&mut r);
                assert!(x.iter().all(|&y| y == x[0]), "torn read {x:?}");
                assert!(x[0] >= last, "went back from {last} to {}", x[0]);
                last = x[0];
            }
        });
    }
}
