//! How the host kernels split work over cores: into a fixed number of parts, whatever the
//! machine, run on rayon's pool (threads that persist across calls, unlike a spawn per call,
//! whose stacks and arenas were a measurable share of a training step), results in part order.
//! A fixed count and an in-order reduction keep the bits independent of the core count.

use std::cell::RefCell;
use std::ops::Range;
use std::sync::{Mutex, PoisonError};
use std::thread::LocalKey;

use rayon::prelude::*;

/// `0..n` cut into at most `count` contiguous, non-empty ranges of near-equal length.
pub fn split(n: usize, count: usize) -> Vec<Range<usize>> {
    let size = n.div_ceil(count.max(1)).max(1);
    (0..count)
        .map(|i| (i * size).min(n)..((i + 1) * size).min(n))
        .filter(|r| !r.is_empty())
        .collect()
}

/// `work(i)` for every part index, in parallel; the results in index order.
pub fn run<T: Send>(parts: usize, work: impl Fn(usize) -> T + Sync + Send) -> Vec<T> {
    (0..parts).into_par_iter().map(work).collect()
}

/// `work(part)` for every part, each task owning its part (mutable slices of shared arrays), in
/// parallel; the results in part order.
pub fn run_each<T: Send, R: Send>(parts: Vec<T>, work: impl Fn(T) -> R + Sync + Send) -> Vec<R> {
    parts.into_par_iter().map(work).collect()
}

/// A product C (`m` rows of `n`) = A B computed in blocks of `block_rows` rows of C side by side:
/// `product(rows, A from the block's first row, the block's rows of C)`, A's rows `rsa` apart.
/// The rows of C are independent, so the blocks give the bits of one call whatever their size.
pub fn product_by_row_blocks<T: Send + Sync>(
    (m, n): (usize, usize),
    block_rows: usize,
    (a, rsa): (&[T], usize),
    c: &mut [T],
    product: impl Fn(usize, &[T], &mut [T]) + Sync,
) {
    if m == 0 || n == 0 {
        return;
    }
    let block_rows = block_rows.max(1);
    c[..m * n]
        .par_chunks_mut(block_rows * n)
        .enumerate()
        // With k = 0, A may be empty: every block then reads nothing of it.
        .for_each(|(i, rows)| {
            let a = a.get(i * block_rows * rsa..).unwrap_or(&[]);
            product(rows.len() / n, a, rows)
        });
}

/// Runs `work` with this thread's buffer in `key`, kept from call to call, so that a hot path
/// neither allocates nor zeroes one each time (the kernels' B panels, the LSTM's gate
/// gradients). A call made while the buffer is in use on the same thread gets a fresh one.
///
/// For scratch that lives inside one call on one thread; buffers that outlive the call and
/// may be freed on another thread (the tapes) go through a [`Recycler`]. The gate gradients
/// taken from the shared recycler instead ran the LSTM's backward about 4% slower (median of
/// nine alternating pairs of `xslider bench model`), so each thread keeps its own.
pub fn with_reused<T: Default + 'static, R>(
    key: &'static LocalKey<RefCell<T>>,
    work: impl FnOnce(&mut T) -> R,
) -> R {
    key.with(|cell| match cell.try_borrow_mut() {
        Ok(mut reused) => work(&mut reused),
        Err(_) => work(&mut T::default()),
    })
}

/// Large f32 buffers kept for reuse. A training step's tapes (the convolutions' activations,
/// the LSTM's gates and states: about 37 MB for a batch of 32, twice that for an adapted step
/// of equal batches) come in the same sizes step after step; given back here when a tape is
/// dropped, the next step writes over them instead of allocating them and zeroing them first.
/// Holds at most its capacity; what would exceed it is freed.
pub struct Recycler {
    buffers: Mutex<Vec<Vec<f32>>>,
    capacity_bytes: usize,
}

/// The tapes' buffers, shared by every training in the process (two at a time fit).
pub static TAPE_BUFFERS: Recycler = Recycler::new(256 << 20);

impl Recycler {
    pub const fn new(capacity_bytes: usize) -> Recycler {
        Recycler {
            buffers: Mutex::new(Vec::new()),
            capacity_bytes,
        }
    }

    /// A buffer of `len` values: zeros where it is new, and where it is reused whatever its
    /// last user left, so the caller writes every element before it reads it. The smallest
    /// held buffer that fits is taken, leaving the larger ones for larger requests.
    pub fn take(&self, len: usize) -> Vec<f32> {
        let reused = {
            let mut buffers = self.buffers.lock().unwrap_or_else(PoisonError::into_inner);
            let best = (0..buffers.len())
                .filter(|&i| buffers[i].capacity() >= len)
                .min_by_key(|&i| buffers[i].capacity());
            best.map(|i| buffers.swap_remove(i))
        };
        match reused {
            Some(mut buffer) => {
                // Shorter: only the added tail is zeroed; longer: cut, no value touched.
                buffer.resize(len, 0.0);
                buffer
            }
            None => vec![0.0; len],
        }
    }

    /// Keeps `buffer` for a later [`Recycler::take`] where the capacity allows, else frees it.
    pub fn give(&self, buffer: Vec<f32>) {
        let bytes = bytes_of(&buffer);
        if bytes == 0 {
            return;
        }
        let mut buffers = self.buffers.lock().unwrap_or_else(PoisonError::into_inner);
        if buffers.iter().map(bytes_of).sum::<usize>() + bytes <= self.capacity_bytes {
            buffers.push(buffer);
        }
    }

    /// The bytes of the buffers held now.
    #[cfg(test)]
    pub fn held_bytes(&self) -> usize {
        let buffers = self.buffers.lock().unwrap_or_else(PoisonError::into_inner);
        buffers.iter().map(bytes_of).sum()
    }
}

fn bytes_of(buffer: &Vec<f32>) -> usize {
    buffer.capacity() * std::mem::size_of::<f32>()
}

#[cfg(test)]
mod tests {
    use std::cell::RefCell;

    use super::{with_reused, Recycler};

    thread_local! {
        static BUFFER: RefCell<Vec<u32>> = const { RefCell::new(Vec::new()) };
    }

    /// A thread's buffer keeps what the last call left in it; a call inside another gets a
    /// fresh one and leaves the outer call's alone.
    #[test]
    fn a_reused_buffer_is_kept_between_calls_and_fresh_inside_one() {
        with_reused(&BUFFER, |b| b.extend([1, 2, 3]));
        let (outer, inner) = with_reused(&BUFFER, |outer| {
            let inner = with_reused(&BUFFER, |inner| {
                inner.push(9);
                inner.clone()
            });
            outer.push(4);
            (outer.clone(), inner)
        });
        assert_eq!(outer, [1, 2, 3, 4]);
        assert_eq!(inner, [9]);
        assert_eq!(with_reused(&BUFFER, |b| b.clone()), [1, 2, 3, 4]);
    }

    /// A buffer given back is handed out again, the smallest that fits, at the length asked for
    /// and keeping its values; what the capacity cannot hold is freed, and a request that no
    /// held buffer fits gets zeros.
    #[test]
    fn a_recycler_hands_back_the_smallest_buffer_that_fits_and_holds_no_more_than_its_capacity() {
        let recycler = Recycler::new(1000 * 4);
        let (small, large) = (vec![1.0f32; 100], vec![2.0f32; 600]);
        let (small_at, large_at) = (small.as_ptr(), large.as_ptr());
        recycler.give(large);
        recycler.give(small);
        recycler.give(vec![3.0f32; 400]); // 1,100 values: over the capacity, freed
        assert_eq!(recycler.held_bytes(), 700 * 4);
        let taken = recycler.take(50);
        assert_eq!((taken.as_ptr(), taken.len()), (small_at, 50));
        assert!(taken.iter().all(|&v| v == 1.0));
        let taken = recycler.take(500);
        assert_eq!((taken.as_ptr(), taken.len()), (large_at, 500));
        assert!(taken.iter().all(|&v| v == 2.0));
        let fresh = recycler.take(200);
        assert!(fresh.len() == 200 && fresh.iter().all(|&v| v == 0.0));
        // Longer than what its last user left: the added values are zeros.
        let mut short = Vec::with_capacity(20);
        short.extend([7.0f32; 10]);
        recycler.give(short);
        let grown = recycler.take(20);
        assert_eq!(grown[..10], [7.0; 10]);
        assert_eq!(grown[10..], [0.0; 10]);
    }
}
