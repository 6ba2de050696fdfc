"""Shared pieces of the benchmark scripts (run them from the repository root)."""
import time


def best_of(fn, reps=3):
    """The fastest of `reps` runs of fn(), in seconds (the least disturbed on a shared machine)."""
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return min(ts)
