//! How the host kernels split work over cores: into a fixed number of parts, whatever the
//! machine, run on rayon's pool (threads that persist across calls, unlike a spawn per call,
//! whose stacks and arenas were a measurable share of a training step), results in part order.
//! A fixed count and an in-order reduction keep the bits independent of the core count.

use std::cell::RefCell;
use std::ops::Range;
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
pub fn with_reused<T: Default + 'static, R>(
    key: &'static LocalKey<RefCell<T>>,
    work: impl FnOnce(&mut T) -> R,
) -> R {
    key.with(|cell| match cell.try_borrow_mut() {
        Ok(mut reused) => work(&mut reused),
        Err(_) => work(&mut T::default()),
    })
}

#[cfg(test)]
mod tests {
    use std::cell::RefCell;

    use super::with_reused;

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
}
