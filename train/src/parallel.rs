//! Data parallelism on CPU: items split across workers, each worker a thread whose candle ops run
//! single-threaded.
//!
//! Why: candle runs most CPU ops on the calling thread, so one step uses one core; a step split
//! into two shards on two threads uses both. Candle's conv and gemm kernels parallelise over the
//! *current* rayon pool, so each worker runs in its own one-thread pool and the workers do not
//! queue behind each other in the global one. Gemm's own split comes from `RAYON_NUM_THREADS`,
//! which `avery train` and `avery eval` set to 1 (see the CLI's `one_thread_per_kernel`).

/// `f(i)` for `i` in `0..n`, in order, on up to `workers` threads (contiguous chunks of `i`). The
/// results do not depend on `workers`; the first error, in index order, is returned.
pub fn map<T: Send, E: Send>(
    n: usize,
    workers: usize,
    f: impl Fn(usize) -> Result<T, E> + Sync,
) -> Result<Vec<T>, E> {
    let workers = workers.clamp(1, n.max(1));
    if workers == 1 {
        return (0..n).map(&f).collect();
    }
    let chunk = n.div_ceil(workers);
    let f = &f;
    let chunks: Vec<Result<Vec<T>, E>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                scope.spawn(move || {
                    let range = (w * chunk)..((w + 1) * chunk).min(n);
                    match rayon::ThreadPoolBuilder::new().num_threads(1).build() {
                        Ok(pool) => pool.install(|| range.map(f).collect()),
                        // No pool (thread limit): still correct, on this thread.
                        Err(_) => range.map(f).collect(),
                    }
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
            })
            .collect()
    });
    let mut out = Vec::with_capacity(n);
    for c in chunks {
        out.extend(c?);
    }
    Ok(out)
}

/// `0..weights.len()` cut into at most `parts` contiguous, non-empty ranges of about equal total
/// weight, in order (so work split by weight, such as variables by size, keeps every core busy).
pub fn balanced_ranges(weights: &[usize], parts: usize) -> Vec<std::ops::Range<usize>> {
    let total: usize = weights.iter().sum();
    let parts = parts.clamp(1, weights.len().max(1));
    let mut out = Vec::with_capacity(parts);
    let (mut start, mut acc) = (0, 0usize);
    for (i, w) in weights.iter().enumerate() {
        acc += w;
        // Close range k once its running total reaches k/parts of the whole.
        let k = out.len() + 1;
        if k < parts && acc * parts >= total * k && i + 1 < weights.len() {
            out.push(start..i + 1);
            start = i + 1;
        }
    }
    if start < weights.len() {
        out.push(start..weights.len());
    }
    out
}

/// Worker threads for evaluation: the machine's cores.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

#[cfg(test)]
mod tests {
    #[test]
    fn results_keep_index_order_and_do_not_depend_on_workers() {
        let one: Result<Vec<usize>, ()> = super::map(7, 1, |i| Ok(i * i));
        for workers in [2, 3, 8] {
            assert_eq!(super::map(7, workers, |i| Ok::<_, ()>(i * i)), one);
        }
        assert_eq!(super::map(0, 4, Ok::<_, ()>), Ok(vec![]));
    }

    #[test]
    fn the_first_error_in_index_order_wins() {
        let r = super::map(10, 3, |i| if i == 4 || i == 8 { Err(i) } else { Ok(i) });
        assert_eq!(r, Err(4));
    }

    #[test]
    fn balanced_ranges_cover_every_index_in_order() {
        let cases: [(&[usize], usize); 6] = [
            (&[], 2),
            (&[5], 2),
            (&[1, 1, 1, 1], 2),
            (&[10, 1, 1, 1, 1, 1], 2),
            (&[0, 0, 3], 3),
            (&[4, 4, 4], 8),
        ];
        for (weights, parts) in cases {
            let r = super::balanced_ranges(weights, parts);
            let flat: Vec<usize> = r.iter().cloned().flatten().collect();
            assert_eq!(
                flat,
                (0..weights.len()).collect::<Vec<_>>(),
                "{weights:?} in {parts}"
            );
            assert!(
                r.len() <= parts.max(1) && r.iter().all(|r| !r.is_empty()),
                "{r:?}"
            );
        }
        assert_eq!(super::balanced_ranges(&[1, 1, 1, 1], 2), vec![0..2, 2..4]);
        assert_eq!(
            super::balanced_ranges(&[10, 1, 1, 1, 1, 1], 2),
            vec![0..1, 1..6]
        );
    }
}
